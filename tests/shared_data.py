"""Where the tests find ``../shared`` (the folder beside the repository that holds
the real Motive exports; see its README): next to the repository, or where the
environment variable ``HIL_SHARED`` says (a git worktree kept elsewhere).  Tests that
need it skip with the path they looked in when it is absent (a fresh clone)."""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ["HIL_SHARED"]) if os.environ.get("HIL_SHARED") else REPO.parent / "shared"
MOTIVE_TESTDATA = SHARED / "testdata" / "motive"

"""``python tests/audited_hil.py LOG ARGS...``: ``hil ARGS...`` with a Python
audit hook that appends to LOG every device the process opens (any path
under /dev, the lab twin's ptys included), every socket it binds or
connects and every file it opens for writing.  Tests use it to show that a
refused command touched nothing."""
import json
import os
import sys

LOG = open(sys.argv[1], "a", buffering=1)


def _hook(event, args):
    try:
        if event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            path = os.fsdecode(args[0])
            mode, flags = (args[1] if len(args) > 1 else None), (args[2] if len(args) > 2 else 0)
            writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or \
                (isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
            if path.startswith("/dev/") or writing:
                LOG.write(json.dumps(["open", path, bool(writing)]) + "\n")
        elif event in ("socket.bind", "socket.connect"):
            LOG.write(json.dumps([event, repr(args[1])]) + "\n")
    except Exception:
        pass


sys.addaudithook(_hook)
sys.argv = ["hil", *sys.argv[2:]]
from hil.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))

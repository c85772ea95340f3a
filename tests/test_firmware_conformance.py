"""The virtual robots against the conformance table (tests/firmware_conformance.py):
every row, SerCom rows over a real pty and real TCP, WiFi rows over real TCP.
On the tree before issue 23, 56 of the table's 120 behaviours failed (64 passed)."""
from __future__ import annotations

import pytest

from firmware_conformance import TABLE, rows, run


@pytest.mark.parametrize("case,transport", list(rows()),
                         ids=[f"{c.protocol}-{t}-{c.name}" for c, t in rows()])
def test_firmware_behaviour(case, transport, no_leaks):
    bad = run(case, transport)
    assert not bad, f"{case.name} ({case.cite}): " + "; ".join(bad)


def test_every_row_cites_the_firmware():
    assert len(TABLE) >= 100
    for c in TABLE:
        assert any(src in c.cite for src in ("Asercom.c", "Asercom2.c", "e_led.c", "e_motors.c",
                                             "socket_e-puck2.c")), c.name
    names = [(c.protocol, c.name) for c in TABLE]
    assert len(names) == len(set(names))

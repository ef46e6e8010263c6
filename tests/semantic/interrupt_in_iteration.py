"""`sadgs ARGS...` in this process, with Ctrl-C pressed in the middle of one semantic iteration.

Usage: python interrupt_in_iteration.py K sadgs-arguments...

A real SIGINT is sent to this process while iteration K (0-based) renders its view, that is after the
iteration has taken the view from the epoch's order and before GSFL, the loss and Adam have run: the point
where a checkpoint written at once would hold a half-done iteration. The render itself runs unchanged.
"""

from __future__ import annotations

import os
import signal
import sys

from sadgs.cli import main
from sadgs.semantic.data import SemanticData

INTERRUPTED_ITERATION = int(sys.argv[1])
render = SemanticData.render
calls = 0


def render_and_press_ctrl_c(self, view, features):
    global calls
    if calls == INTERRUPTED_ITERATION:
        os.kill(os.getpid(), signal.SIGINT)
    calls += 1
    return render(self, view, features)


SemanticData.render = render_and_press_ctrl_c
sys.exit(main(sys.argv[2:]))

"""`sadgs ARGS...` in this process, with Ctrl-C pressed in the middle of one training iteration.

Usage: python interrupt_in_render.py STAGE K sadgs-arguments...   (STAGE: geometry or semantic)

A real SIGINT is sent to this process while iteration K (0-based) of that stage renders its view, that is
after the iteration has chosen its view and before the loss, the backward pass and the optimiser step have
run: the point where a checkpoint written at once would hold a half-done iteration. The render itself runs
unchanged; nothing else is replaced.
"""

from __future__ import annotations

import os
import signal
import sys

from sadgs.cli import main
from sadgs.geometry.trainer import GeometryTrainer
from sadgs.semantic.data import SemanticData

STAGE, INTERRUPTED_ITERATION = sys.argv[1], int(sys.argv[2])
OWNER = {"geometry": GeometryTrainer, "semantic": SemanticData}[STAGE]
render = OWNER.render
calls = 0


def render_and_press_ctrl_c(self, *args, **kwargs):
    global calls
    if calls == INTERRUPTED_ITERATION:
        os.kill(os.getpid(), signal.SIGINT)
    calls += 1
    return render(self, *args, **kwargs)


OWNER.render = render_and_press_ctrl_c
sys.exit(main(sys.argv[3:]))

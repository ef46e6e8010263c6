"""L_sad pinned on values computed by hand."""

import math

import pytest
import torch

from sadgs.semantic.loss import sad_loss


def test_sad_loss_matches_the_paper_equation():
    projected = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    targets = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # pixel 1: ‖(1,0,0)‖ = 1, cos = 1 → 1 + 0;  pixel 2: ‖(-1,1,0)‖ = √2, cos = 0 → √2 + ½
    expected = (1.0 + math.sqrt(2) + 0.5) / 2
    assert float(sad_loss(projected, targets)) == pytest.approx(expected)


def test_sad_loss_of_no_pixels_is_zero_with_a_graph():
    projected = torch.zeros(0, 3, requires_grad=True)
    loss = sad_loss(projected, torch.zeros(0, 3))
    loss.backward()
    assert loss.item() == 0.0 and projected.grad is not None

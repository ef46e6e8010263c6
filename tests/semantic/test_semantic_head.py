import pytest
import torch

from sadgs.errors import SadgsError
from sadgs.semantic.head import ProjectionHead, load_head, save_head


def test_head_round_trip(tmp_path):
    torch.manual_seed(0)
    head = ProjectionHead(16, 128, 384)
    save_head(head, tmp_path, encoder="minilm")
    loaded, encoder = load_head(tmp_path)
    x = torch.randn(5, 16)
    assert encoder == "minilm"
    torch.testing.assert_close(loaded(x), head(x))


def test_corrupt_head_is_a_one_line_error(tmp_path):
    save_head(ProjectionHead(4, 8, 3), tmp_path, encoder="minilm")
    (tmp_path / "head.safetensors").write_bytes(b"garbage")
    with pytest.raises(SadgsError, match="head.safetensors"):
        load_head(tmp_path)

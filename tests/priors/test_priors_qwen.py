"""The Qwen3-VL backend's loading and generation path on a tiny randomly initialised model, built from its
own config classes and a minimal word-level tokenizer (no download), saved to disk and loaded back."""

from __future__ import annotations

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError
from sadgs.priors.describe import AnswerCache, describe_tracks, outlined_crop
from sadgs.priors.vlm_qwen import QwenVLDescriber

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
if not hasattr(transformers, "Qwen3VLForConditionalGeneration"):
    pytest.skip("this transformers has no Qwen3-VL", allow_module_level=True)

SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]
WORDS = ["<unk>", "user", "assistant", "name", "the", "outlined", "object", "wooden", "bird", "mug", "red", "a"]
TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }} "
    "{% for part in message['content'] %}{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}{% endfor %}<|im_end|> {% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant {% endif %}"
)


@pytest.fixture(scope="module")
def tiny_qwen(tmp_path_factory):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration, Qwen3VLProcessor
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    vocab = {w: i for i, w in enumerate(WORDS + SPECIALS)}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.add_special_tokens(SPECIALS)
    tok.decoder = decoders.WordPiece(prefix="##")
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<|endoftext|>", eos_token="<|im_end|>")
    vision = dict(patch_size=16, merge_size=2, temporal_patch_size=2)
    processor = Qwen3VLProcessor(
        image_processor=Qwen2VLImageProcessor(**vision, min_pixels=32 * 32, max_pixels=64 * 64),
        tokenizer=tokenizer,
        video_processor=Qwen3VLVideoProcessor(**vision),
        chat_template=TEMPLATE,
    )
    config = Qwen3VLConfig(
        text_config=dict(
            vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
            num_key_value_heads=1, head_dim=16, max_position_embeddings=512,
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [4, 2, 2], "mrope_interleaved": True},
        ),
        vision_config=dict(
            depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=32, patch_size=16,
            spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=64, deepstack_visual_indexes=[0],
        ),
        image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
        vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
    )
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("qwen3-vl-tiny")
    processor.save_pretrained(path)
    Qwen3VLForConditionalGeneration(config).save_pretrained(path)
    return path


def test_qwen3_vl_loads_from_disk_and_answers_with_text(tiny_qwen, tmp_path):
    cfg = PriorsConfig(max_new_tokens=4, temperature=0.0, max_answer_words=6, crop_size=64)
    describer = QwenVLDescriber(tiny_qwen, cfg, "cpu")
    image = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    mask = np.zeros((40, 60), dtype=bool)
    mask[10:25, 15:40] = True
    views = {1: [("001.jpg", outlined_crop(image, mask, cfg))]}
    cache = AnswerCache(tmp_path)
    first = describe_tracks(views, describer, cfg, cache)
    assert first.asked == 1
    answer = next(iter(first.tracks.values()))[0]["text"] if first.tracks else first.log[0]["answer"]
    assert isinstance(answer, str) and all(w in {*WORDS, *(w.lower() for w in WORDS)} for w in answer.split())
    again = describe_tracks(views, describer, cfg, cache)
    assert again.asked == 0 and again.tracks == first.tracks


def test_qwen3_vl_folder_without_weights_is_one_line(tmp_path):
    with pytest.raises(SadgsError, match="no Qwen3-VL weights") as err:
        QwenVLDescriber(tmp_path, PriorsConfig(), "cpu")
    assert "\n" not in str(err.value)

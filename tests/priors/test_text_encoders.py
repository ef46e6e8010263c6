"""Text encoders: the three backends with real architectures and tokenizers (random weights), the cache, errors."""

from __future__ import annotations

import gzip
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from sadgs.config import TextEncoderConfig
from sadgs.errors import SadgsError
from sadgs.priors.text_encoders import CachedTextEncoder, get_text_encoder, parse_encoder_name

TEXTS = ["a red apple", "wooden chair", "a red apple on a plate"]


@pytest.fixture
def minilm(minilm_encoder):
    return minilm_encoder


def _assert_unit(vectors: np.ndarray, n: int, dim: int) -> None:
    assert vectors.shape == (n, dim) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)


def test_minilm_unit_vectors_and_semantics(minilm) -> None:
    vectors = minilm.encode(TEXTS)
    _assert_unit(vectors, 3, 384)
    assert minilm.name == "minilm" and minilm.dim == 384
    sims = vectors @ vectors.T
    assert sims[0, 2] > sims[0, 1]  # paraphrase closer than an unrelated object
    assert minilm.encode([]).shape == (0, 384)


def test_cache_reuses_vectors_and_rebuilds_when_corrupt(minilm, tmp_path: Path) -> None:
    class Counting(type(minilm)):  # counts the texts that reach the model
        def __init__(self, inner):
            self.__dict__.update(inner.__dict__)
            self.seen: list[str] = []

        def _encode_batch(self, texts):
            self.seen += texts
            return super()._encode_batch(texts)

    inner = Counting(minilm)
    cached = CachedTextEncoder(inner, tmp_path)
    first = cached.encode(TEXTS + [TEXTS[0]])
    assert sorted(inner.seen) == sorted(TEXTS)  # duplicates encoded once
    again = CachedTextEncoder(inner, tmp_path).encode(TEXTS[::-1])
    assert sorted(inner.seen) == sorted(TEXTS)  # nothing new reached the model
    np.testing.assert_array_equal(again, first[:3][::-1])
    np.testing.assert_allclose(first[:3], minilm.encode(TEXTS), atol=1e-6)

    cached.path.write_bytes(b"not a safetensors file")
    with pytest.warns(UserWarning, match="corrupt text-embedding cache"):
        rebuilt = CachedTextEncoder(inner, tmp_path).encode(TEXTS[:1])
    np.testing.assert_allclose(rebuilt, first[:1], atol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        CachedTextEncoder(inner, tmp_path).encode(TEXTS[:1])  # the rebuilt file is valid


@pytest.mark.parametrize("name", ["", "clip", "openclip:", "openclip:ViT-B-16", "openclip:/laion", "hf-clip:", "minilm2"])
def test_unparseable_names(name: str) -> None:
    with pytest.raises(SadgsError, match="not understood"):
        parse_encoder_name(name)


# ---- open_clip -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def openclip_checkpoint(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """A randomly initialised ViT-B-16 saved as a checkpoint file, and its own embedding of TEXTS."""
    import open_clip
    import torch
    from safetensors.torch import save_file

    torch.manual_seed(0)
    model = open_clip.create_model("ViT-B-16", pretrained=None).eval()
    tokenizer = open_clip.get_tokenizer("ViT-B-16")
    with torch.no_grad():
        expected = model.encode_text(tokenizer(TEXTS)).numpy()
    path = tmp_path_factory.mktemp("openclip") / "open_clip_model.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    return path, expected / np.linalg.norm(expected, axis=1, keepdims=True)


def test_openclip_from_checkpoint_path(openclip_checkpoint) -> None:
    path, expected = openclip_checkpoint
    encoder = get_text_encoder(TextEncoderConfig(name=f"openclip:ViT-B-16/{path}"), None)
    vectors = encoder.encode(TEXTS)
    _assert_unit(vectors, 3, 512)
    np.testing.assert_allclose(vectors, expected, atol=1e-5)
    assert encoder.name == f"openclip:ViT-B-16/{path.resolve()}"


def test_openclip_tag_from_hub_cache_only(openclip_checkpoint, tmp_path: Path, monkeypatch) -> None:
    path, expected = openclip_checkpoint
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    name = "openclip:ViT-B-16/laion2b_s34b_b88k"
    with pytest.raises(SadgsError, match=r"not in the local cache \(expected under .*models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K"):
        get_text_encoder(TextEncoderConfig(name=name), None)
    # the hub's cache layout: refs/main names the snapshot that holds the file
    repo = tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("0" * 40)
    (repo / "snapshots" / ("0" * 40)).mkdir(parents=True)
    (repo / "snapshots" / ("0" * 40) / "open_clip_model.safetensors").symlink_to(path)
    encoder = get_text_encoder(TextEncoderConfig(name=name), None)
    assert encoder.name == name
    np.testing.assert_allclose(encoder.encode(TEXTS), expected, atol=1e-5)


@pytest.mark.parametrize(
    "name, message",
    [
        ("openclip:NoSuchArch/laion2b_s34b_b88k", "unknown open_clip architecture"),
        ("openclip:ViT-B-16/missing/weights.pt", "neither a checkpoint file nor an open_clip pretrained tag"),
    ],
)
def test_openclip_bad_names(name: str, message: str) -> None:
    with pytest.raises(SadgsError, match=message):
        get_text_encoder(TextEncoderConfig(name=name), None)


def test_openclip_wrong_checkpoint(tmp_path: Path) -> None:
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(SadgsError, match="cannot load as open_clip ViT-B-16 weights"):
        get_text_encoder(TextEncoderConfig(name=f"openclip:ViT-B-16/{bad}"), None)


# ---- transformers CLIP ---------------------------------------------------------------------------


def _clip_tokenizer_files(directory: Path) -> None:
    """vocab.json + merges.txt of the CLIP BPE, derived from open_clip's bpe_simple_vocab_16e6.txt.gz.

    CLIP's vocabulary is the 256 byte symbols, the same with '</w>', one token per merge (first 48894
    merges of the file), then <|startoftext|> and <|endoftext|>: 49408 tokens.
    """
    import open_clip.tokenizer as oct

    lines = gzip.open(oct.default_bpe(), "rt", encoding="utf-8").read().split("\n")
    merges = lines[1 : 49152 - 256 - 2 + 1]
    byte_symbols = list(oct.bytes_to_unicode().values())
    vocab = byte_symbols + [s + "</w>" for s in byte_symbols] + ["".join(m.split()) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    (directory / "vocab.json").write_text(json.dumps({tok: i for i, tok in enumerate(vocab)}), encoding="utf-8")
    (directory / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8")


@pytest.fixture(scope="module")
def hf_clip_dir(tmp_path_factory) -> Path:
    import torch
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    directory = tmp_path_factory.mktemp("hfclip")
    _clip_tokenizer_files(directory)
    tokenizer = CLIPTokenizer(str(directory / "vocab.json"), str(directory / "merges.txt"))
    torch.manual_seed(0)
    config = CLIPTextConfig(
        vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
        projection_dim=24, max_position_embeddings=77,
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id,
    )
    CLIPTextModelWithProjection(config).save_pretrained(str(directory))
    tokenizer.save_pretrained(str(directory))
    return directory


def test_hf_clip_encoder(hf_clip_dir: Path) -> None:
    import torch
    from transformers import CLIPTextModelWithProjection, CLIPTokenizer

    encoder = get_text_encoder(TextEncoderConfig(name=f"hf-clip:{hf_clip_dir}"), None)
    assert encoder.dim == 24 and encoder.name == f"hf-clip:{hf_clip_dir.resolve()}"
    vectors = encoder.encode(TEXTS)
    _assert_unit(vectors, 3, 24)
    # one text alone gives the same vector as inside a padded batch (the EOS pooling ignores padding)
    np.testing.assert_allclose(encoder.encode(TEXTS[1:2])[0], vectors[1], atol=1e-5)
    tokenizer = CLIPTokenizer.from_pretrained(str(hf_clip_dir))
    assert tokenizer("a red apple").input_ids == [49406, 320, 736, 3055, 49407]  # the real CLIP BPE ids
    model = CLIPTextModelWithProjection.from_pretrained(str(hf_clip_dir)).eval()
    with torch.no_grad():
        ref = model(**tokenizer(TEXTS[:1], return_tensors="pt")).text_embeds.numpy()
    np.testing.assert_allclose(vectors[0], ref[0] / np.linalg.norm(ref[0]), atol=1e-5)


def test_hf_clip_missing_dir(tmp_path: Path) -> None:
    with pytest.raises(SadgsError, match="hf-clip model directory not found"):
        get_text_encoder(TextEncoderConfig(name=f"hf-clip:{tmp_path / 'nope'}"), None)
    with pytest.raises(SadgsError, match="no config.json"):
        get_text_encoder(TextEncoderConfig(name=f"hf-clip:{tmp_path}"), None)

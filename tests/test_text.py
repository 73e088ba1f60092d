"""Text encoders (MiniLM offline, tiny CLIP, precomputed files), their cache, and covariate tokens."""

import json
import math
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from monai_igg.networks.text import (
    DEFAULT_COVARIATES,
    CLIPTextEncoder,
    CovariateEmbedding,
    CovariateSpec,
    MiniLMTextEncoder,
    PrecomputedTextEncoder,
    TextEmbedding,
    covariates_to_tensor,
    minilm_model_path,
)

WORDS = ["a", "year", "old", "female", "male", "follow", "up", "after", "years", "mild", "brain", "plant", "growth"]


@pytest.fixture
def no_network(monkeypatch):
    """Offline as in deployment: HF_HUB_OFFLINE=1 and any socket connection fails loudly."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")

    def _refuse(*args, **kwargs):
        raise RuntimeError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", _refuse)
    monkeypatch.setattr(socket, "create_connection", _refuse)


def test_text_embedding_helpers():
    e = TextEmbedding(torch.ones(2, 3, 4), torch.tensor([[1, 1, 0], [0, 0, 0]]).bool(), torch.ones(2, 4))
    assert e.is_null.tolist() == [False, True]
    longer = e.fit_length(5)
    assert longer.tokens.shape == (2, 5, 4) and not longer.mask[:, 3:].any() and longer.tokens[:, 3:].abs().sum() == 0
    assert e.fit_length(2).tokens.shape == (2, 2, 4)
    both = TextEmbedding.cat([e, TextEmbedding.null(1, 4, length=1)])
    assert both.tokens.shape == (3, 3, 4) and both.is_null.tolist() == [False, True, True]
    assert e.repeat_interleave(2).is_null.tolist() == [False, False, True, True]
    with pytest.raises(ValueError, match="mask"):
        TextEmbedding(torch.ones(2, 3, 4), torch.ones(2, 2).bool(), torch.ones(2, 4))


def test_precomputed_pt_npz_cache_and_null(tmp_path, monkeypatch):
    table = {"cognitively normal": torch.randn(6), "alzheimer": torch.randn(3, 6)}
    torch.save(table, tmp_path / "emb.pt")
    enc = PrecomputedTextEncoder(tmp_path / "emb.pt")
    out = enc.encode(["alzheimer", "", "cognitively normal", "   "])
    assert out.tokens.shape == (4, 3, 6)
    assert out.is_null.tolist() == [False, True, False, True]
    assert out.mask.sum(1).tolist() == [3, 0, 1, 0]
    assert torch.allclose(out.pooled[0], table["alzheimer"].mean(0))
    assert torch.equal(out.tokens[2, 0], table["cognitively normal"]) and out.tokens[1].abs().sum() == 0
    assert enc.cache_size == 2
    with pytest.raises(ValueError, match="not found"):
        enc.encode(["unknown text"])
    with pytest.raises(ValueError, match="single str"):
        enc.encode("alzheimer")

    # npz with explicit masks and pooled vectors
    emb = np.random.rand(2, 4, 5).astype(np.float32)
    mask = np.array([[1, 1, 0, 0], [1, 1, 1, 1]], dtype=bool)
    np.savez(tmp_path / "emb.npz", texts=np.array(["x", "y"]), embeddings=emb, mask=mask, pooled=emb[:, 0])
    enc2 = PrecomputedTextEncoder(tmp_path / "emb.npz", cache_file=tmp_path / "cache.pt")
    e2 = enc2.encode(["x", "y"])
    assert e2.mask.sum(1).tolist() == [2, 4]
    assert np.allclose(e2.pooled.numpy(), emb[:, 0]) and np.allclose(e2.tokens[0, :2].numpy(), emb[0, :2])
    enc2.save_cache()
    again = PrecomputedTextEncoder(tmp_path / "emb.npz", cache_file=tmp_path / "cache.pt")
    assert again.cache_size == 2
    # a save that dies half-way leaves the previous cache whole (temp file + rename), and no temp file
    good = (tmp_path / "cache.pt").read_bytes()

    def dying_save(obj, f, *a, **k):
        Path(f).write_bytes(good[: len(good) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(OSError, match="disk full"):
        again.save_cache()
    monkeypatch.undo()
    assert (tmp_path / "cache.pt").read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    with pytest.raises(ValueError, match="written by encoder"):
        PrecomputedTextEncoder(tmp_path / "emb.pt", cache_file=tmp_path / "cache.pt")
    with pytest.raises(FileNotFoundError):
        PrecomputedTextEncoder(tmp_path / "missing.pt")


def test_minilm_offline_pools_like_sentence_transformers(no_network):
    enc = MiniLMTextEncoder()
    texts = ["72-year-old female, mild cognitive impairment; follow-up after 3.1 years.",
             "", "Komatsuna plant growth over 24 hours."]
    out = enc.encode(texts)
    assert enc.model_path == minilm_model_path()  # the wheel's copy, no download
    assert enc.embedding_dim == 384 and out.tokens.shape[-1] == 384
    assert out.is_null.tolist() == [False, True, False]
    assert torch.allclose(out.pooled[[0, 2]].norm(dim=1), torch.ones(2), atol=1e-5)
    assert out.pooled[1].abs().sum() == 0
    # the sentence embedding of the model's sentence-transformers pipeline (Transformer -> mean Pooling ->
    # Normalize), recomputed here: the masked mean of the last hidden states of a padded batch, by an explicit loop
    # over the real tokens, then L2-normalised
    real = [texts[0], texts[2]]
    batch = enc.tokenizer(real, padding=True, truncation=True, max_length=enc.max_length, return_tensors="pt")
    assert not batch["attention_mask"].all()  # the shorter text is padded
    with torch.no_grad():
        hidden = enc.model(**batch).last_hidden_state
    for i, k in enumerate((0, 2)):
        total, count = torch.zeros(hidden.shape[-1]), 0
        for t in range(hidden.shape[1]):
            if batch["attention_mask"][i, t]:
                total, count = total + hidden[i, t], count + 1
        mean = total / count
        assert torch.allclose(out.pooled[k], mean / mean.norm(), atol=1e-5)
        assert out.mask[k].sum() == count
        # each text alone, unpadded: the plain mean of its tokens, and the same tokens
        alone = enc.tokenizer([texts[k]], truncation=True, max_length=enc.max_length, return_tensors="pt")
        with torch.no_grad():
            own = enc.model(**alone).last_hidden_state[0]
        assert own.shape[0] == count
        assert torch.allclose(out.tokens[k, :count], own, atol=1e-4)
        plain = own.mean(0)
        assert torch.allclose(out.pooled[k], plain / plain.norm(), atol=1e-4)
    # cached: a second call does not run the model
    calls = []
    enc.model.register_forward_hook(lambda *a: calls.append(1))
    enc.encode(texts)
    assert calls == []


def _tiny_clip(path):
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    chars = sorted(set("".join(WORDS)) | set("0123456789.,;-"))
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in chars:
        vocab.setdefault(c, len(vocab))
        vocab.setdefault(c + "</w>", len(vocab))
    for w in WORDS:
        vocab.setdefault(w + "</w>", len(vocab))
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt"), pad_token="<|endoftext|>")
    model_dir = path / "clip"
    tok.save_pretrained(model_dir)
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=4, max_position_embeddings=40, bos_token_id=0, eos_token_id=1,
                         pad_token_id=1)
    CLIPTextModel(cfg).save_pretrained(model_dir)
    return model_dir


def test_clip_tiny_saved_model(tmp_path, no_network):
    model_dir = _tiny_clip(tmp_path)
    enc = CLIPTextEncoder(model_dir)
    texts = ["a female brain", "plant growth after 3 years", ""]
    out = enc.encode(texts)
    assert enc.embedding_dim == 32 and out.tokens.shape[-1] == 32
    assert out.is_null.tolist() == [False, False, True]
    # lengths and pooled vectors are those of the model itself
    batch = enc.tokenizer(texts[:2], padding=True, return_tensors="pt")
    assert out.mask[:2].sum(1).tolist() == batch["attention_mask"].sum(1).tolist()
    with torch.no_grad():
        ref = enc.model(**batch)
    assert torch.allclose(out.pooled[:2], ref.pooler_output, atol=1e-5)
    n = int(batch["attention_mask"][0].sum())
    assert torch.allclose(out.tokens[0, :n], ref.last_hidden_state[0, :n], atol=1e-5)
    with pytest.raises(FileNotFoundError):
        CLIPTextEncoder(tmp_path / "does-not-exist")


def test_covariate_tokens():
    emb = CovariateEmbedding(DEFAULT_COVARIATES, embed_dim=8)
    x = covariates_to_tensor(DEFAULT_COVARIATES, {"interval": [1.0, 4.0], "age": [70, 80], "sex": ["M", "F"],
                                                  "diagnosis": ["AD", None]}, 2)
    assert x[:, 0].tolist() == [1.0, 4.0] and x[:, 2].tolist() == [1.0, 0.0]
    assert x[0, 3] == 2.0 and math.isnan(float(x[1, 3]))
    tok = emb(x)
    assert tok.shape == (2, 4, 8)
    # a missing diagnosis is the learned missing-value token, a known one is not
    assert torch.equal(tok[1, 3], emb.null[3]) and not torch.equal(tok[0, 3], emb.null[3])
    # different intervals give different interval tokens, same sex index gives identical sex tokens
    assert not torch.allclose(tok[0, 0], tok[1, 0])
    same = emb(covariates_to_tensor(DEFAULT_COVARIATES, {"sex": ["M", "M"]}, 2))
    assert torch.equal(same[0, 2], same[1, 2]) and torch.equal(same[0, 0], emb.null[0])
    tok.sum().backward()
    assert emb.null.grad[3].abs().sum() > 0
    with pytest.raises(ValueError, match="unknown category"):
        covariates_to_tensor(DEFAULT_COVARIATES, {"diagnosis": ["XYZ"]}, 1)
    with pytest.raises(ValueError, match="unknown keys"):
        covariates_to_tensor(DEFAULT_COVARIATES, {"weight": [3.0]}, 1)
    with pytest.raises(ValueError, match=r"\(B, K\)"):
        covariates_to_tensor(DEFAULT_COVARIATES, torch.zeros(2, 3), 2)
    with pytest.raises(ValueError, match="kind"):
        CovariateSpec("x", kind="ordinal")

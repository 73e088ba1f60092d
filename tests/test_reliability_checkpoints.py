"""Reliability of checkpoints, caches and model files: bad inputs fail clearly or fall back, a pickle payload
never runs, and a training process killed in the middle of a checkpoint save resumes to the same weights."""

from __future__ import annotations

import io
import json
import os
import pickle
import signal
import warnings
from pathlib import Path

import pytest
import torch

from monai_igg.engines.bundle import export_autoencoder, last_checkpoint
from monai_igg.engines.checkpoint import (
    AtomicCheckpointSaver,
    atomic_torch_save,
    find_latest_checkpoint,
    load_checkpoint_file,
)
from monai_igg.engines.inference import inference_items
from monai_igg.engines.stage1 import latest_checkpoint, load_autoencoder
from monai_igg.engines.stage2 import (
    LatentDataset,
    build_stage2_trainer,
    compute_latents,
    find_last_checkpoint,
    load_diffusion,
)
from monai_igg.evaluation import evaluate_igg
from monai_igg.geodesic import FluidMetric
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.text import PrecomputedTextEncoder, TextEmbedding

MARKER = "pwned_marker"


class _Payload:
    """A pickle whose loading would create ``MARKER`` in the current folder (through ``os.system``)."""

    def __reduce__(self):
        return (os.system, (f"touch {MARKER}",))


def _autoencoder() -> NeurEPDiffAutoencoder:
    torch.manual_seed(0)
    return NeurEPDiffAutoencoder(2, 1, latent_channels=4, downsample=4, num_steps=4, metric=FluidMetric(2.0, 1.0, 2),
                                 fno_modes=2, fno_width=8, fno_layers=2, channels=(8, 16))


def _diffusion() -> LatentGeodesicDiffusion:
    torch.manual_seed(0)
    return LatentGeodesicDiffusion(2, 4, 5, (4, 4), (16, 16), text_embed_dim=6, cross_attention_dim=16,
                                   channels=(8, 8), attention_levels=(False, False), num_head_channels=8,
                                   norm_num_groups=8, num_train_timesteps=20)


def _latent_dataset(n: int = 4) -> LatentDataset:
    g = torch.Generator().manual_seed(3)
    return LatentDataset(torch.randn(n, 5, 4, 4, 4, generator=g), torch.rand(n, 1, 16, 16, generator=g),
                         torch.rand(n, 1, 16, 16, generator=g), [""] * n, TextEmbedding.null(n, 6), None, "fp")


def _good_stage1(path: Path) -> Path:
    export_autoencoder(_autoencoder(), path)
    return path


def _good_stage2(path: Path) -> Path:
    net = _diffusion()
    atomic_torch_save({"config": dict(net.config), "network": net.state_dict()}, path)
    return path


def _truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def _payload_file(path: Path, zipped: bool = True) -> Path:
    if zipped:
        torch.save({"network": _Payload()}, path)  # torch's zip format with a malicious data.pkl
    else:
        path.write_bytes(pickle.dumps({"network": _Payload()}))  # a bare (legacy) pickle
    return path


def _trainer_state(epoch: int, epoch_length: int = 1) -> dict:
    return {"network": {"w": torch.full((3,), float(epoch))},
            "trainer": {"epoch_length": epoch_length, "iteration": epoch * epoch_length, "max_epochs": 9}}


def _epoch_files(folder: Path, epochs) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for e in epochs:
        torch.save(_trainer_state(e), folder / f"checkpoint_epoch={e}.pt")


# ---------------------------------------------------------------------------------------------- probes
# Each probe builds a bad (or good) input in a temporary folder and calls one public entry point.
# Returns (callable, the path the message must name). Outcomes: "clear error" (ValueError / FileNotFoundError
# naming the input), "warning + fallback" (a RuntimeWarning naming the skipped file, a usable result), "fine".
def _p_truncated_ae(d):
    return lambda: load_autoencoder(p), (p := _truncate(_good_stage1(d / "autoencoder.pt")))


def _p_empty_ae(d):
    (p := d / "autoencoder.pt").write_bytes(b"")
    return lambda: load_autoencoder(p), p


def _p_random_bytes_diffusion(d):
    (p := d / "diffusion.pt").write_bytes(bytes(range(256)) * 3)
    return lambda: load_diffusion(p), p


def _p_truncated_diffusion(d):
    return lambda: load_diffusion(p), (p := _truncate(_good_stage2(d / "diffusion.pt"), 0.9))


def _p_diffusion_as_ae(d):
    return lambda: load_autoencoder(p), (p := _good_stage2(d / "diffusion.pt"))


def _p_ae_as_diffusion(d):
    return lambda: load_diffusion(p), (p := _good_stage1(d / "autoencoder.pt"))


def _p_list_as_ae(d):
    torch.save([1, 2, 3], p := d / "autoencoder.pt")
    return lambda: load_autoencoder(p), p


def _p_no_network_entry(d):
    torch.save({"config": dict(_diffusion().config)}, p := d / "diffusion.pt")
    return lambda: load_diffusion(p), p


def _p_missing_ae(d):
    return lambda: load_autoencoder(p), (p := d / "nothing_here.pt")


def _p_wrong_weights(d):
    state = torch.load(_good_stage1(d / "a.pt"), weights_only=True)
    state["network"] = {k: v[..., :1] if v.ndim else v for k, v in state["network"].items()}
    torch.save(state, p := d / "autoencoder.pt")
    return lambda: load_autoencoder(p), p


def _p_payload_ae(d):
    return lambda: load_autoencoder(p), (p := _payload_file(d / "autoencoder.pt"))


def _p_payload_diffusion_legacy(d):
    return lambda: load_diffusion(p), (p := _payload_file(d / "diffusion.pt", zipped=False))


def _p_payload_latent_cache(d):
    return lambda: LatentDataset.load(p), (p := _payload_file(d / "latents_training.pt"))


def _p_payload_text_embeddings(d):
    return lambda: PrecomputedTextEncoder(p), (p := _payload_file(d / "emb.pt"))


def _p_payload_text_cache(d):
    torch.save({"stable": torch.randn(6)}, d / "emb.pt")
    p = _payload_file(d / "text_cache.pt")
    return lambda: PrecomputedTextEncoder(d / "emb.pt", cache_file=p), p


def _p_payload_resume_file(d):
    p = _payload_file(d / "checkpoint_epoch=3.pt")
    return lambda: build_stage2_trainer(_diffusion(), _latent_dataset(), resume=p, progress=False), p


def _p_truncated_resume_file(d):
    _epoch_files(d, [2])
    p = _truncate(d / "checkpoint_epoch=2.pt")
    return lambda: build_stage2_trainer(_diffusion(), _latent_dataset(), resume=p, progress=False), p


def _p_zero_templates_datalist(d):
    (p := d / "datalist.json").write_text(json.dumps({"training": [], "test": []}))
    return lambda: inference_items(p, "test"), p


def _p_zero_templates_max_items(d):
    (d / "t.nii.gz").write_bytes(b"x")
    items = [{"source": str(d / "t.nii.gz"), "text": ""}]
    return lambda: inference_items(items=items, max_items=0), "max_items=0"


def _p_zero_pairs_evaluate(d):
    (p := d / "datalist.json").write_text(json.dumps({"training": [], "test": []}))
    return lambda: evaluate_igg(None, None, p, d / "eval"), p


def _p_truncated_newest_epoch(d):
    _epoch_files(d, [1, 2, 3])
    _truncate(d / "checkpoint_epoch=3.pt")
    return lambda: latest_checkpoint(d), d / "checkpoint_epoch=3.pt"


def _p_payload_newest_epoch(d):
    _epoch_files(d, [1, 2])
    _payload_file(d / "checkpoint_epoch=3.pt")
    return lambda: find_last_checkpoint(d), d / "checkpoint_epoch=3.pt"


def _p_corrupt_final(d):
    _epoch_files(d, [1])
    (d / "checkpoint_final.pt").write_bytes(b"\x00" * 64)
    return lambda: last_checkpoint(d), d / "checkpoint_final.pt"


def _p_truncated_latent_cache(d):
    _latent_dataset().save(p := d / "latents_training.pt")
    _truncate(p, 0.3)
    return lambda: compute_latents(_autoencoder(), _pairs(), cache_file=p, progress=False), p


def _p_payload_latent_cache_recompute(d):
    p = _payload_file(d / "latents_training.pt")
    return lambda: compute_latents(_autoencoder(), _pairs(), cache_file=p, progress=False), p


def _p_good_ae(d):
    return lambda: load_autoencoder(p), (p := _good_stage1(d / "autoencoder.pt"))


def _p_good_diffusion(d):
    return lambda: load_diffusion(p), (p := _good_stage2(d / "diffusion.pt"))


def _p_newer_final(d):
    _epoch_files(d, [1, 2])
    torch.save(_trainer_state(4), p := d / "checkpoint_final.pt")
    return lambda: find_latest_checkpoint(d), p


def _p_midepoch_final(d):
    _epoch_files(d, [1, 2])
    torch.save({**_trainer_state(3), "trainer": {"epoch_length": 4, "iteration": 10}}, d / "checkpoint_final.pt")
    return lambda: find_latest_checkpoint(d), d / "checkpoint_epoch=2.pt"


def _pairs(n: int = 2, batched: bool = False) -> list[dict]:
    g = torch.Generator().manual_seed(0)
    if batched:  # one collated batch, as a loader would give
        return [{"source": torch.rand(n, 1, 16, 16, generator=g), "target": torch.rand(n, 1, 16, 16, generator=g)}]
    return [{"source": torch.rand(1, 16, 16, generator=g), "target": torch.rand(1, 16, 16, generator=g)}
            for _ in range(n)]


PROBES = [
    # (probe name, input, expected outcome)
    ("truncated stage-1 file -> load_autoencoder", _p_truncated_ae, "clear error"),
    ("empty stage-1 file -> load_autoencoder", _p_empty_ae, "clear error"),
    ("random bytes -> load_diffusion", _p_random_bytes_diffusion, "clear error"),
    ("truncated stage-2 file -> load_diffusion", _p_truncated_diffusion, "clear error"),
    ("diffusion file given as autoencoder", _p_diffusion_as_ae, "clear error"),
    ("autoencoder file given as diffusion", _p_ae_as_diffusion, "clear error"),
    ("a list instead of a checkpoint dict", _p_list_as_ae, "clear error"),
    ("checkpoint without 'network'", _p_no_network_entry, "clear error"),
    ("missing autoencoder file", _p_missing_ae, "clear error"),
    ("weights of the wrong shape for the config", _p_wrong_weights, "clear error"),
    ("pickle payload -> load_autoencoder", _p_payload_ae, "clear error"),
    ("legacy pickle payload -> load_diffusion", _p_payload_diffusion_legacy, "clear error"),
    ("pickle payload -> LatentDataset.load", _p_payload_latent_cache, "clear error"),
    ("pickle payload -> precomputed text embeddings", _p_payload_text_embeddings, "clear error"),
    ("pickle payload -> text-encoder cache_file", _p_payload_text_cache, "clear error"),
    ("pickle payload -> stage-2 resume file", _p_payload_resume_file, "clear error"),
    ("truncated stage-2 resume file", _p_truncated_resume_file, "clear error"),
    ("inference datalist with zero templates", _p_zero_templates_datalist, "clear error"),
    ("inference items cut to zero by max_items", _p_zero_templates_max_items, "clear error"),
    ("evaluate datalist with zero pairs", _p_zero_pairs_evaluate, "clear error"),
    ("truncated newest epoch file -> latest_checkpoint", _p_truncated_newest_epoch, "warning + fallback"),
    ("pickle payload as newest epoch file -> find_last_checkpoint", _p_payload_newest_epoch, "warning + fallback"),
    ("corrupt checkpoint_final.pt -> last_checkpoint", _p_corrupt_final, "warning + fallback"),
    ("truncated latent cache -> compute_latents", _p_truncated_latent_cache, "warning + fallback"),
    ("pickle payload latent cache -> compute_latents", _p_payload_latent_cache_recompute, "warning + fallback"),
    ("valid exported autoencoder", _p_good_ae, "fine"),
    ("valid exported diffusion", _p_good_diffusion, "fine"),
    ("final checkpoint newer than the epoch files", _p_newer_final, "fine"),
    ("mid-epoch final checkpoint ranks below epoch files", _p_midepoch_final, "fine"),
]


# words by which a message says what is wrong (not just that something failed)
_WHAT_IS_WRONG = ("truncated", "corrupt", "does not exist", "lacks", "expected a dictionary", "do not fit",
                  "does not hold", "is not a stage-", "zero templates", "no 'test' pairs", "refused")


@pytest.mark.parametrize("name,probe,outcome", PROBES, ids=[p[0] for p in PROBES])
def test_bad_input_probe(name, probe, outcome, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a payload would create MARKER here
    call, named = probe(tmp_path)
    named = str(named)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if outcome == "clear error":
            with pytest.raises((ValueError, FileNotFoundError)) as err:
                call()
            msg = str(err.value)
            assert named in msg, msg
            assert any(w in msg for w in _WHAT_IS_WRONG), msg
            if "given as" in name:
                assert "It looks like a stage-" in msg, msg
        else:
            result = call()
    assert not (tmp_path / MARKER).exists(), "a pickle payload ran"
    ours = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning) and named in str(w.message)]
    if outcome == "warning + fallback":
        assert ours, f"no warning naming {named}: {[str(w.message) for w in caught]}"
        if isinstance(result, LatentDataset):  # recomputed, and the cache is readable again
            assert len(result) == 2 and len(LatentDataset.load(named)) == 2
        else:
            assert result is not None and str(result) != named and Path(result).name.startswith("checkpoint_epoch=")
            assert load_checkpoint_file(result)["network"]["w"][0] == int(Path(result).stem.split("=")[-1])
    elif outcome == "fine":
        assert not ours
        if isinstance(result, Path):
            assert str(result) == named
        else:
            assert isinstance(result, (NeurEPDiffAutoencoder, LatentGeodesicDiffusion))


def test_payload_guard_is_real(tmp_path, monkeypatch):
    """The probe payload does run when unpickled unsafely, so the probes above would see it."""
    monkeypatch.chdir(tmp_path)
    pickle.loads(pickle.dumps(_Payload()))
    assert (tmp_path / MARKER).exists()


def test_atomic_saver_keeps_previous_file_when_a_save_fails(tmp_path, monkeypatch):
    from ignite.engine import Engine

    save_dict = {"net": torch.nn.Linear(2, 2), "head": torch.nn.Linear(2, 1)}
    engine = Engine(lambda e, b: None)
    AtomicCheckpointSaver(save_dir=str(tmp_path), save_dict=save_dict, save_interval=1, n_saved=1,
                          epoch_level=True).attach(engine)
    real_save, calls = torch.save, []

    def failing_save(obj, f, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            f.write(b"partial")
            raise OSError("disk full")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        engine.run([0], max_epochs=3)
    # ignite had asked to remove epoch 1 before writing epoch 2; the removal waits for a completed save
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint_epoch=1.pt"]
    assert load_checkpoint_file(tmp_path / "checkpoint_epoch=1.pt", required_keys=("net", "head"))
    engine2 = Engine(lambda e, b: None)
    AtomicCheckpointSaver(save_dir=str(tmp_path), save_dict=save_dict, save_interval=1, n_saved=1,
                          epoch_level=True).attach(engine2)
    monkeypatch.setattr(torch, "save", real_save)
    engine2.run([0], max_epochs=2)
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint_epoch=2.pt"]  # the deferred removal ran


# ------------------------------------------------------------------------------------ kill during save
def _reseed(engine) -> None:
    # the RNG stream is not part of a checkpoint: tie it to the iteration so that a resumed run draws the same
    torch.manual_seed(1000 + engine.state.iteration)


def _train(stage: str, ckpt_dir: Path, resume: bool) -> tuple[int, dict]:
    """A tiny deterministic 4-epoch run with a checkpoint every epoch (``n_saved=1``).

    Returns:
        the first epoch it ran (1, or the one after the resumed checkpoint) and its final weights.
    """
    from ignite.engine import Events
    from torch.utils.data import DataLoader

    from monai_igg.engines.stage1 import build_stage1_trainer

    torch.manual_seed(0)
    if stage == "1":
        net = NeurEPDiffAutoencoder(2, 1, latent_channels=4, downsample=4, num_steps=2, metric=FluidMetric(2.0, 1.0, 2),
                                    fno_modes=2, fno_width=4, fno_layers=1, channels=(8, 16))
        trainer = build_stage1_trainer(net, _pairs(2, batched=True), schedule=[("autoencoder", 2), ("joint", 2)],
                                       lr=1e-2, checkpoint_dir=ckpt_dir, checkpoint_interval=1, n_saved=1,
                                       progress=False, resume=resume)
        weights = net.state_dict
    else:
        net = _diffusion()
        ds = _latent_dataset()
        net.fit_normalization(ds.latents, ds.templates)
        trainer = build_stage2_trainer(net, DataLoader(ds, batch_size=2, shuffle=False), max_epochs=4, lr=1e-2,
                                       checkpoint_dir=ckpt_dir, checkpoint_interval=1, n_saved=1, progress=False,
                                       resume=resume)

        def weights():
            ema = {"ema." + k: v for k, v in trainer.ema.state_dict().items() if torch.is_tensor(v)}
            return {**net.state_dict(), **ema}

    trainer.add_event_handler(Events.ITERATION_STARTED, _reseed)
    first: list[int] = []
    trainer.add_event_handler(Events.EPOCH_STARTED, lambda e: first.append(e.state.epoch))
    trainer.run()
    return first[0], {k: v.detach().clone() for k, v in weights().items()}


def _killed_during_save(stage: str, ckpt_dir: Path, kill_at: int) -> int:
    """Run :func:`_train` in a forked child whose ``kill_at``-th ``torch.save`` writes half of its bytes and
    then SIGKILLs the child, as a ``kill -9`` during a checkpoint write would. Returns the wait status."""
    pid = os.fork()
    if pid == 0:  # the child never returns into pytest
        try:
            torch.set_num_threads(1)
            real_save, count = torch.save, [0]

            def dying_save(obj, f, *args, **kwargs):
                count[0] += 1
                if count[0] == kill_at:
                    buf = io.BytesIO()
                    real_save(obj, buf, *args, **kwargs)
                    fh = f if hasattr(f, "write") else open(f, "wb")
                    fh.write(buf.getvalue()[: len(buf.getvalue()) // 2])
                    fh.flush()
                    os.fsync(fh.fileno())
                    os.kill(os.getpid(), signal.SIGKILL)
                return real_save(obj, f, *args, **kwargs)

            torch.save = dying_save
            _train(stage, ckpt_dir, resume=False)
        finally:
            os._exit(3)
    return os.waitpid(pid, 0)[1]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
@pytest.mark.parametrize("stage", ["1", "2"])
def test_kill_during_checkpoint_save_then_resume(stage, tmp_path):
    ckpt = tmp_path / "ckpt"
    status = _killed_during_save(stage, ckpt, kill_at=3)  # the interval save of epoch 3 of 4
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status
    # the interrupted write left the epoch-2 file intact and no truncated *.pt behind
    assert sorted(p.name for p in ckpt.glob("*.pt")) == ["checkpoint_epoch=2.pt"]
    assert load_checkpoint_file(ckpt / "checkpoint_epoch=2.pt")["trainer"]["iteration"] > 0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same arithmetic as in the child
    try:
        first, got = _train(stage, ckpt, resume=True)
        assert first == 3  # resumed from epoch 2, not restarted
        _, ref = _train(stage, tmp_path / "reference", resume=False)
    finally:
        torch.set_num_threads(threads)
    assert got.keys() == ref.keys() and len(ref) > 0
    for k in ref:
        assert torch.equal(got[k], ref[k]), k

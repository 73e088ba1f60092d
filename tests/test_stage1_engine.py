import copy
import math

import pytest
import torch
from ignite.engine import Events

from monai_igg.engines.stage1 import (
    PairPrepareBatch,
    Stage1Schedule,
    build_stage1_trainer,
    latest_checkpoint,
    load_autoencoder,
)
from monai_igg.geodesic import FluidMetric, integrate, shoot, warp
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder

METRIC = FluidMetric(alpha=2.0, gamma=1.0, power=2)


def _pairs(n=32, batch=2, seed=1):
    """Smooth blob images and targets deformed along known geodesics (an exact solution exists)."""
    yy, xx = torch.meshgrid(torch.arange(n).float(), torch.arange(n).float(), indexing="ij")
    img = (((yy - 16) ** 2 + (xx - 16) ** 2) < 64).float() + 0.5 * (((yy - 10) ** 2 + (xx - 20) ** 2) < 9).float()
    source = METRIC.apply(img[None, None], -0.2).repeat(batch, 1, 1, 1)
    v0 = METRIC.random_velocity(batch, (n, n), max_displacement=2.0, generator=torch.Generator().manual_seed(seed))
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=4))
    return [{"source": source, "target": warp(source, phi_inv[:, -1])}]


def _ae(seed=0, **kw):
    torch.manual_seed(seed)
    args = dict(
        spatial_dims=2, in_channels=1, latent_channels=8, downsample=4, num_steps=4, metric=METRIC,
        fno_modes=4, fno_width=8, fno_layers=2, channels=(8, 16),
    )
    args.update(kw)
    return NeurEPDiffAutoencoder(**args)


def _record(trainer):
    log = []
    trainer.add_event_handler(
        Events.ITERATION_COMPLETED,
        lambda e: log.append((e.state.stage, {k: float(v) for k, v in e.state.output[0].items()})),
    )
    return log


def test_schedule():
    s = Stage1Schedule([("autoencoder", 2), ("propagator", 0), ("joint", 3), ("propagator", 1)])
    assert s.total_epochs == 6
    assert [s.stage_at(e) for e in range(1, 8)] == ["autoencoder"] * 2 + ["joint"] * 3 + ["propagator"] * 2
    assert Stage1Schedule({"autoencoder": 1, "joint": 1}).stages == [("autoencoder", 1), ("joint", 1)]
    with pytest.raises(ValueError, match="unknown stage"):
        Stage1Schedule([("decoder", 2)])
    with pytest.raises(ValueError, match="at least one"):
        Stage1Schedule([("joint", 0)])
    with pytest.raises(ValueError, match="epochs"):
        Stage1Schedule([("joint", -1)])


def test_tiny_overfit_and_stage_freezing():
    data = _pairs()
    ae = _ae()
    trainer = build_stage1_trainer(
        ae, data, schedule=[("autoencoder", 180), ("propagator", 15), ("joint", 5)], lr=5e-3, progress=False,
    )
    log = _record(trainer)
    snapshots = {}

    def snap(engine):
        snapshots[engine.state.epoch] = copy.deepcopy(ae.state_dict())

    trainer.add_event_handler(Events.EPOCH_COMPLETED(event_filter=lambda e, ev: ev in (1, 180, 195)), snap)
    trainer.run()
    assert len(log) == 200
    ae_losses = [o["loss"] for s, o in log if s == "autoencoder"]
    assert ae_losses[-1] <= 0.1 * ae_losses[0], (ae_losses[0], ae_losses[-1])
    geo = [o["geodesic"] for s, o in log if s == "propagator"]
    assert geo[-1] < geo[0]
    assert set(log[-1][1]) == {"loss", "similarity", "energy", "geodesic"}
    # autoencoder stage: the propagator is untouched; propagator stage: encoder and decoder frozen
    for k in snapshots[1]:
        before, after_ae, after_prop = snapshots[1][k], snapshots[180][k], snapshots[195][k]
        if k.startswith("propagator."):
            assert torch.equal(before, after_ae), k
        else:
            assert torch.equal(after_ae, after_prop), k
    changed = [k for k in snapshots[1] if k.startswith("propagator.") and not torch.equal(snapshots[180][k],
                                                                                          snapshots[195][k])]
    assert changed  # ... and the propagator did train there
    assert trainer.state.stage == "joint" and trainer.state.epoch == 200


def test_checkpoint_resume_restores_state(tmp_path):
    data = _pairs(seed=2)
    schedule = [("autoencoder", 1), ("propagator", 1), ("joint", 1)]
    kwargs = dict(schedule=schedule, checkpoint_dir=tmp_path, checkpoint_interval=1, progress=False, lr=1e-3)

    # uninterrupted reference run
    ref = _ae(seed=0)
    build_stage1_trainer(ref, data, **{**kwargs, "checkpoint_dir": tmp_path / "ref"}).run()

    # interrupted after epoch 2
    ae = _ae(seed=0)
    trainer = build_stage1_trainer(ae, data, **kwargs)
    saved = {}

    def stop(engine):
        saved.update(network=copy.deepcopy(ae.state_dict()), optimizer=copy.deepcopy(engine.optimizer.state_dict()),
                     stage=engine.state.stage, epoch=engine.state.epoch)
        engine.terminate()

    trainer.add_event_handler(Events.EPOCH_COMPLETED(once=2), stop)
    trainer.run()
    assert latest_checkpoint(tmp_path).name == "checkpoint_epoch=2.pt"
    assert saved["stage"] == "propagator"

    # a fresh model (other seed) resumes: weights, optimiser state, stage and epoch come back
    resumed = _ae(seed=123)
    trainer2 = build_stage1_trainer(resumed, data, **kwargs)
    restored = {}

    def grab(engine):
        restored.update(network=copy.deepcopy(resumed.state_dict()),
                        optimizer=copy.deepcopy(engine.optimizer.state_dict()),
                        stage=engine.state.stage, epoch=engine.state.epoch)

    trainer2.add_event_handler(Events.STARTED, grab)
    trainer2.run()
    assert restored["stage"] == "propagator" and restored["epoch"] == 2
    for k, v in saved["network"].items():
        assert torch.equal(restored["network"][k], v), k
    opt_a, opt_b = saved["optimizer"], restored["optimizer"]
    assert opt_a["param_groups"] == opt_b["param_groups"]
    assert opt_a["state"].keys() == opt_b["state"].keys() and len(opt_a["state"]) > 0
    for i in opt_a["state"]:
        for name, value in opt_a["state"][i].items():
            assert torch.equal(opt_b["state"][i][name], value), (i, name)
    # the resumed run finishes the schedule exactly like the uninterrupted one
    assert trainer2.state.epoch == 3 and trainer2.state.stage == "joint"
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, msg=k)

    # the checkpoint rebuilds the model on its own
    model = load_autoencoder(tmp_path / "checkpoint_final.pt")
    s, f = data[0]["source"], data[0]["target"]
    torch.testing.assert_close(model(s, f)["velocities"], resumed(s, f)["velocities"])
    # and refuses to resume into a network of another configuration
    other = _ae(latent_channels=4)
    with pytest.raises(ValueError, match="config"):
        build_stage1_trainer(other, data, **kwargs).run()


def test_validation_metrics_and_tensorboard(tmp_path):
    data = _pairs(seed=3)
    trainer = build_stage1_trainer(
        _ae(), data, schedule=[("autoencoder", 1), ("joint", 1)], val_loader=data, val_interval=1,
        tensorboard_dir=tmp_path / "tb", progress=True,
    )
    trainer.run()
    metrics = trainer.evaluator.state.metrics
    assert set(metrics) == {
        "val_velocity_rel_l2", "val_velocity_mae", "val_deformation_error", "val_image_error",
        "val_ssim", "val_folding_fraction", "val_detjac_min",
    }
    assert metrics["val_folding_fraction"] == 0.0 and metrics["val_detjac_min"] > 0
    assert -1.0 <= metrics["val_ssim"] <= 1.0
    assert all(v >= 0 for k, v in metrics.items() if k != "val_ssim")
    assert trainer.evaluator.state.epoch == 2
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())


def test_bad_batches_and_arguments():
    prepare = PairPrepareBatch()
    with pytest.raises(ValueError, match=r"missing keys \['target'\]"):
        prepare({"source": torch.zeros(1, 1, 8, 8), "image": torch.zeros(1, 1, 8, 8)})
    with pytest.raises(ValueError, match="dict"):
        prepare((torch.zeros(1), torch.zeros(1)))
    bad = [{"source": torch.rand(2, 1, 32, 32), "target": torch.rand(2, 1, 32, 28)}]
    trainer = build_stage1_trainer(_ae(), bad, schedule=[("autoencoder", 1)], progress=False)
    with pytest.raises(ValueError, match=r"\(2, 1, 32, 32\).*\(2, 1, 32, 28\)"):
        trainer.run()
    with pytest.raises(ValueError, match="NeurEPDiffAutoencoder"):
        build_stage1_trainer(torch.nn.Linear(2, 2), bad)
    with pytest.raises(ValueError, match="interval"):
        build_stage1_trainer(_ae(), bad, checkpoint_interval=0)
    with pytest.raises(ValueError, match="joint_registration"):
        build_stage1_trainer(_ae(), bad, joint_registration="stationary")


def test_cosine_per_stage_learning_rate(tmp_path):
    """Within each stage the rate falls along a half cosine to lr_min_factor * lr; it restarts per stage."""
    data = _pairs(seed=3) * 4  # 4 iterations per epoch
    ae = _ae(seed=0)
    lr = 1e-3
    trainer = build_stage1_trainer(ae, data, schedule=[("autoencoder", 2), ("propagator", 1)], lr=lr,
                                   lr_schedule="cosine_per_stage", lr_min_factor=0.1, progress=False,
                                   checkpoint_dir=tmp_path, checkpoint_interval=1)
    rates = []
    trainer.add_event_handler(Events.ITERATION_STARTED, lambda e: rates.append(e.optimizer.param_groups[0]["lr"]))
    trainer.run()
    assert len(rates) == 12
    assert rates[0] == pytest.approx(lr)  # start of stage 1
    assert rates[4] == pytest.approx(lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5))))  # its middle
    assert all(a > b for a, b in zip(rates[:7], rates[1:8]))  # falls monotonically within the stage
    assert rates[8] == pytest.approx(lr)  # the propagator stage restarts
    assert min(rates) > 0.1 * lr - 1e-12
    # the schedule's state is part of the checkpoint (an interrupted run resumes at the same rate)
    assert "lr_scheduler" in torch.load(latest_checkpoint(tmp_path), weights_only=True)
    with pytest.raises(ValueError, match="lr_schedule"):
        build_stage1_trainer(_ae(), data, lr_schedule="step")


def test_identity_pairs_join_the_image_stages_only():
    data = _pairs(seed=4)  # batch of 2
    ae = _ae(seed=0)
    seen = []
    real = ae.forward

    def spy(source, target, *args, **kwargs):
        same = [bool(torch.equal(s, t)) for s, t in zip(source, target)]
        seen.append((kwargs.get("path"), source.shape[0], same))
        return real(source, target, *args, **kwargs)

    ae.forward = spy
    build_stage1_trainer(ae, data, schedule=[("autoencoder", 1), ("propagator", 1), ("joint", 1)],
                         identity_fraction=0.5, progress=False).run()
    assert [s[:2] for s in seen] == [("numerical", 3), ("both", 2), ("both", 3)]
    assert seen[0][2] == [False, False, True]  # the appended pair is (s, s)
    with pytest.raises(ValueError, match="identity_fraction"):
        build_stage1_trainer(_ae(), data, identity_fraction=1.5)

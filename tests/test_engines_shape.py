"""Both trainers are MONAI ``SupervisedTrainer`` iterations: MONAI's events in order, gradient clipping on
``BACKWARD_COMPLETED``, gradient accumulation, one argument set for both factories and the EMA on
``torch.optim.swa_utils.AveragedModel``."""

import copy
import inspect

import pytest
import torch
from ignite.engine import Events
from monai.engines.utils import IterationEvents
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DataLoader

from monai_igg.engines.common import EMAModel, GradientClipHandler, unwrap_network
from monai_igg.engines.latents import LatentDataset
from monai_igg.engines.stage1 import build_stage1_trainer
from monai_igg.engines.stage2 import build_stage2_trainer
from monai_igg.geodesic import FluidMetric
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.text import TextEmbedding

METRIC = FluidMetric(alpha=2.0, gamma=1.0, power=2)
EVENTS = (IterationEvents.FORWARD_COMPLETED, IterationEvents.LOSS_COMPLETED, IterationEvents.BACKWARD_COMPLETED,
          IterationEvents.MODEL_COMPLETED, Events.ITERATION_COMPLETED)


def _ae(seed=0):
    torch.manual_seed(seed)
    return NeurEPDiffAutoencoder(2, 1, latent_channels=4, downsample=4, num_steps=2, metric=METRIC, fno_modes=2,
                                 fno_width=4, fno_layers=1, channels=(8, 8))


def _pairs(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 1, 16, 16, generator=g)
    return {"source": src, "target": torch.roll(src, 1, dims=-1)}


def _latents(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return LatentDataset(torch.randn(n, 3, 2, 4, 4, generator=g), torch.rand(n, 1, 16, 16, generator=g),
                         torch.rand(n, 1, 16, 16, generator=g), [""] * n, TextEmbedding.null(n, 1))


def _diffusion(seed=0):
    torch.manual_seed(seed)
    return LatentGeodesicDiffusion(2, 2, 3, (4, 4), (16, 16), text_embed_dim=4, cross_attention_dim=8,
                                   channels=(8, 8), attention_levels=(False, False), num_head_channels=8,
                                   norm_num_groups=8, num_train_timesteps=10)


def _stage1(**kw):
    return build_stage1_trainer(_ae(), [_pairs()], schedule=[("autoencoder", 1)], progress=False, **kw)


def _stage2(**kw):
    return build_stage2_trainer(_diffusion(), _latents(), max_epochs=1, batch_size=4, progress=False, **kw)


def _grad_norm(net):
    return float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in net.parameters() if p.grad is not None])))


@pytest.mark.parametrize("build", [_stage1, _stage2])
def test_iteration_fires_monai_events_in_order(build):
    trainer = build()
    fired = []
    for event in EVENTS:
        trainer.add_event_handler(event, lambda e, ev=event: fired.append(ev))
    trainer.run()
    assert fired == list(EVENTS) * trainer.state.iteration


@pytest.mark.parametrize("build", [_stage1, _stage2])
def test_gradient_clipping_runs_on_backward_completed(build):
    norms = {}
    for clip in (None, 1e-3):
        torch.manual_seed(0)
        trainer = build(grad_clip=clip)
        # attached after the trainer's own handlers: sees the gradient the optimiser will step with
        trainer.add_event_handler(IterationEvents.BACKWARD_COMPLETED,
                                  lambda e, c=clip: norms.setdefault(c, _grad_norm(e.network)))
        trainer.run()
    assert norms[None] > 1e-2  # the unclipped gradient is larger than the bound, so clipping does something
    assert norms[1e-3] == pytest.approx(1e-3, rel=1e-4)
    with pytest.raises(ValueError, match="max_norm"):
        GradientClipHandler(0.0)


def test_gradient_accumulation_equals_one_large_batch():
    """Stage 1 draws no random numbers: two accumulated half batches step like the whole batch."""
    data = _pairs(4)
    halves = [{k: v[:2] for k, v in data.items()}, {k: v[2:] for k, v in data.items()}]
    results = []
    for loader, acc in (([data], 1), (halves, 2)):
        ae = _ae()
        opt = torch.optim.SGD(ae.parameters(), lr=1e-3)
        trainer = build_stage1_trainer(ae, loader, schedule=[("autoencoder", 2)], optimizer=opt, progress=False,
                                       accumulation_steps=acc)
        steps = []
        trainer.add_event_handler(IterationEvents.MODEL_COMPLETED,
                                  lambda e, s=steps, m=ae: s.append(copy.deepcopy(m.encoder.state_dict())))
        trainer.run()
        results.append((ae.state_dict(), steps))
    (full, full_steps), (acc, acc_steps) = results
    for k, v in full.items():
        torch.testing.assert_close(acc[k], v, rtol=1e-5, atol=1e-6, msg=k)
    # the first half batch only accumulates: the weights do not move until the second
    for k, v in acc_steps[0].items():
        torch.testing.assert_close(v, _ae().encoder.state_dict()[k], msg=k)
    assert len(full_steps) == 2 and len(acc_steps) == 4


def test_ema_updates_once_per_optimiser_step():
    data = _latents(4)
    trainer = build_stage2_trainer(_diffusion(), DataLoader(data, batch_size=1), max_epochs=2, progress=False,
                                   accumulation_steps=2, ema_decay=0.5, lr=1e-2)
    assert isinstance(trainer.ema, AveragedModel) and isinstance(trainer.ema, EMAModel)
    net = unwrap_network(trainer.network)
    expected = {k: v.detach().clone() for k, v in net.named_parameters()}
    updates = []

    def _expect(engine):
        if engine.state.iteration % 2 == 0:  # the optimiser stepped (2 accumulated items per step)
            d = min(0.5, (1 + len(updates)) / (10 + len(updates)))  # the warm-up decay of update n
            for k, p in net.named_parameters():
                expected[k] = d * expected[k] + (1 - d) * p.detach()
            updates.append(engine.state.iteration)

    trainer.add_event_handler(Events.ITERATION_COMPLETED, _expect)
    trainer.run()
    assert trainer.state.iteration == 8 and trainer.ema.num_updates == len(updates) == 4
    averaged = dict(trainer.ema.module.named_parameters())
    moved = [k for k, p in net.named_parameters() if not torch.equal(p, _diffusion().state_dict()[k])]
    assert moved
    for k in expected:
        torch.testing.assert_close(averaged[k], expected[k], msg=k)
    assert not trainer.ema.module.training and not any(p.requires_grad for p in trainer.ema.module.parameters())
    # the checkpointed EMA weights load into a plain network
    plain = LatentGeodesicDiffusion.from_config(net.config)
    plain.load_state_dict({k[len("module."):]: v for k, v in trainer.ema.state_dict().items()
                           if k.startswith("module.")})


def test_both_factories_take_one_argument_set():
    shared = ["network", "train_loader", "device", "max_epochs", "optimizer", "loss_function", "train_handlers",
              "val_loader", "val_interval", "checkpoint_dir", "checkpoint_interval", "n_saved", "resume",
              "tensorboard_dir", "grad_clip", "accumulation_steps", "amp", "progress", "inferer"]
    s1, s2 = (inspect.signature(f).parameters for f in (build_stage1_trainer, build_stage2_trainer))
    for name in shared:
        assert name in s1 and name in s2, name
        if name not in ("max_epochs",):  # stage 1 defaults to its schedule's total, stage 2 to 100 epochs
            assert s1[name].default == s2[name].default, name
    assert list(s1)[: len(shared) - 1] == list(s2)[: len(shared) - 1] == shared[:-1]


@pytest.mark.parametrize("build", [_stage1, _stage2])
def test_train_handlers_are_used_as_given(build):
    seen = []

    class Probe:
        def attach(self, engine):
            engine.add_event_handler(Events.ITERATION_COMPLETED, lambda e: seen.append(e.state.iteration))

    trainer = build(train_handlers=[Probe()])
    trainer.run()
    assert seen == list(range(1, trainer.state.iteration + 1))

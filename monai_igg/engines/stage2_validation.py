"""Validation of stage 2 by sampling: :class:`Stage2Evaluator` samples a sequence per validation pair with the EMA
weights (:class:`~monai_igg.engines.sampler.IGGSampler`) and scores it against the real follow-up."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import ignite.distributed as idist
import torch
from ignite.metrics import Metric
from monai.engines import SupervisedEvaluator
from monai.metrics import SSIMMetric
from monai.utils import CommonKeys as Keys

from monai_igg.engines.latents import TARGET, _batch_conditions, _plain, _text_for
from monai_igg.engines.sampler import IGGSampler

__all__ = ["Stage2Evaluator"]


class _SampleMean(Metric):
    """Mean of per-sample values ``(B,)`` over all validation samples (ignite's ``Average`` would treat a
    1-d tensor as one feature vector)."""

    def reset(self) -> None:
        self._sum, self._count = 0.0, 0

    def update(self, output: torch.Tensor) -> None:
        v = torch.as_tensor(output).detach().reshape(-1).to(torch.float64)
        self._sum += float(v.sum())
        self._count += int(v.numel())

    def compute(self) -> float:
        # every rank validates its share of the pairs (a DistributedSampler): sum over the ranks
        total = idist.all_reduce(torch.tensor([self._sum, float(self._count)], dtype=torch.float64))
        return float(total[0] / total[1]) if float(total[1]) else float("nan")


class Stage2Evaluator(SupervisedEvaluator):
    """Samples one sequence per validation pair and scores it against the real follow-up.

    Output per iteration: ``pred`` (last sampled frame ``(B, C, *S)``), ``label`` (the target),
    ``ssim`` ``(B,)`` (MONAI ``SSIMMetric``, ``data_range`` from config), ``folding`` ``(B,)`` (folded
    voxel fraction) — averaged by the ignite metrics ``val_ssim`` (key metric) and ``val_folding``.

    Args:
        device, val_data_loader: as in ``SupervisedEvaluator`` (collated :class:`LatentDataset` items).
        sampler: :class:`IGGSampler` (built on the EMA weights by :func:`build_stage2_trainer`).
        num_inference_steps, image_scale, text_scale: sampling settings.
        data_range, win_size: SSIM settings.
        seed: seed of the sampling noise (same noise every validation round).
        val_handlers: MONAI handlers.
    """

    def __init__(self, device: torch.device | str, val_data_loader: Iterable, sampler: IGGSampler,
                 num_inference_steps: int = 20, image_scale: float = 1.0, text_scale: float = 1.0,
                 data_range: float = 1.0, win_size: int = 7, seed: int = 0,
                 val_handlers: Sequence | None = None, **kwargs: Any) -> None:
        metrics = {"val_ssim": _SampleMean(output_transform=lambda o: o["ssim"])}
        extra = {"val_folding": _SampleMean(output_transform=lambda o: o["folding"])}
        super().__init__(device=device, val_data_loader=val_data_loader, network=sampler.diffusion,
                         key_val_metric=metrics, additional_metrics=extra, val_handlers=val_handlers,
                         decollate=False, **kwargs)
        self.sampler = sampler
        self.num_inference_steps = num_inference_steps
        self.image_scale, self.text_scale = image_scale, text_scale
        self.seed = seed
        self.ssim = None
        self.data_range, self.win_size = data_range, win_size

    def _iteration(self, engine: Any, batchdata: dict[str, Any]) -> dict:
        device = engine.state.device
        template, text, cov = _batch_conditions(batchdata, device)
        text = _text_for(self.sampler.diffusion, text)
        target = _plain(batchdata[TARGET]).to(device, torch.float32)
        gen = torch.Generator(device=device).manual_seed(self.seed + engine.state.iteration)
        res = self.sampler.sample(template, text, cov, num_samples=1, image_scale=self.image_scale,
                                  text_scale=self.text_scale, num_inference_steps=self.num_inference_steps,
                                  generator=gen)
        last = res.images[:, -1]
        if self.ssim is None:
            win = min(self.win_size, *template.shape[2:])
            win -= 1 - win % 2  # SSIM needs an odd window
            self.ssim = SSIMMetric(spatial_dims=template.ndim - 2, data_range=self.data_range, win_size=win)
        ssim = self.ssim(last, target).reshape(-1)
        engine.state.output = {Keys.IMAGE: template, Keys.LABEL: target, Keys.PRED: last,
                               "ssim": ssim, "folding": res.folding_fraction}
        return engine.state.output

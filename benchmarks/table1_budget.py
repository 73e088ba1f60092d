"""Cost of one training iteration of the image-space VDM against IGG's stage 2, at the bundles' quick settings.

Table 1 trains the VDM with IGG's stage-2 epochs and batch size; this script says what that budget costs per
iteration, as a ratio to IGG's stage-2 iteration measured in the same process (same threads, same load):

    python benchmarks/table1_budget.py [--dataset brain|plant] [--patch_sizes 8,4] [--repeats 3] [--threads 2]

Both networks get the bundle's ``diffusion_config`` and the stage-2 batch size; the inputs are random tensors of
the right shapes (the cost does not depend on the values).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from monai_igg.baselines import VideoDiffusionBaseline
from monai_igg.networks.covariates import covariate_specs
from monai_igg.networks.diffusion import LatentGeodesicDiffusion

BUNDLES = {"brain": ("igg_brain_mri", 1, 64, 8), "plant": ("igg_plant", 3, 32, 4)}
KEYS = ("cross_attention_dim", "max_text_tokens", "channels", "attention_levels", "num_res_blocks",
        "num_head_channels", "norm_num_groups", "template_drop_prob", "text_drop_prob", "num_train_timesteps",
        "schedule", "prediction_type", "context_to_timestep", "covariate_drop_prob")


def _iteration_time(net: torch.nn.Module, batch: int, repeats: int) -> float:
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    x = torch.randn(batch, *net.latent_geodesic_shape)
    template = torch.rand(batch, net.image_channels, *net.image_shape)
    times = []
    for _ in range(repeats + 1):  # the first call pays one-time costs
        start = time.perf_counter()
        out = net(x, torch.randint(0, net.num_train_timesteps, (batch,)), template=template)
        out.square().mean().backward()
        opt.step()
        opt.zero_grad()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="brain", choices=sorted(BUNDLES))
    p.add_argument("--patch_sizes", default=None, help="comma-separated VDM patch sizes (default: Table 1's)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    bundle, channels, size, default_patch = BUNDLES[args.dataset]
    configs = Path(__file__).resolve().parents[1] / "bundles" / bundle / "configs"
    quick = json.loads((configs / "quick.json").read_text())
    cfg = {k: quick["diffusion_config"][k] for k in KEYS}
    ae = quick["autoencoder_config"]
    frames = int(quick["num_steps"]) + 1
    batch = int(quick["diffusion_training"]["batch_size"])
    specs = list(covariate_specs("brain" if args.dataset == "brain" else "plant"))
    shape = (size, size)
    igg = LatentGeodesicDiffusion(2, ae["latent_channels"], frames, [s // ae["downsample"] for s in shape], shape,
                                  channels, covariates=specs, **cfg)
    base = _iteration_time(igg, batch, args.repeats)
    print(f"{args.dataset}: IGG stage 2 (latent {ae['latent_channels']} x {frames} x "
          f"{size // ae['downsample']}^2, batch {batch}): {base:.3f} s / iteration")
    patches = [int(x) for x in args.patch_sizes.split(",")] if args.patch_sizes else [default_patch]
    for patch in patches:
        vdm = VideoDiffusionBaseline(2, frames, shape, channels, patch_size=patch, covariates=specs, **cfg)
        t = _iteration_time(vdm, batch, args.repeats)
        print(f"  VDM patch {patch} (grid {size // patch}^2, {vdm.latent_channels} channels / frame): {t:.3f} s / "
              f"iteration = {t / base:.2f} x IGG")


if __name__ == "__main__":
    main()

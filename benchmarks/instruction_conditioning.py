"""Does an instruction typed alone condition the sample? Text only (parser on / off), covariates only, both.

For the held-out templates of a trained brain bundle (one per test subject) it samples the future of each
template under four conditionings and reports the mean ventricular expansion (weighted mean DetJac of
phi_1 over the baseline ventricle map):

- ``text``: the instruction text only; :func:`monai_igg.transforms.parse_instruction` fills the covariates;
- ``text_noparse``: the instruction text only, parser off (what the text encoder alone carries);
- ``covariates``: the covariate tokens only (null text);
- ``both``: text and covariates.

Then the same for five paraphrases of each instruction, and a dose grid (0.5-5 years, CN and AD) for
``text``, ``text_noparse`` and ``both``: Spearman rho of expansion against interval, the share of cells
where AD expands more than CN, and the largest per-interval difference between text only and both.

    python benchmarks/instruction_conditioning.py --output_dir outputs/igg_brain_quick --threads 2

Everything is sampled with fixed seeds, so the parser-on rows differ from ``both`` only through what the
parser reads.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np
import torch
from monai.utils import convert_to_tensor

from monai_igg.data import LongitudinalDataset
from monai_igg.engines.inference import build_text_encoder
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage1 import load_autoencoder
from monai_igg.engines.stage2 import load_diffusion
from monai_igg.evaluation import region_expansion, spearman

SEX = {"F": ("female", "woman"), "M": ("male", "man")}
DX = {"CN": ("cognitively normal", "healthy control"), "AD": ("Alzheimer's disease", "AD")}
CELLS = (("CN", 0.5), ("AD", 5.0))
DOSES = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0)


def instruction(t: dict, dx: str, years: float, form: int = 0) -> str:
    """The project's own wording (form 0) and four paraphrases of it."""
    age, (sex_a, sex_b), (dx_a, dx_b) = t["age"], SEX[t["sex"]], DX[dx]
    return [
        f"{age:.0f}-year-old {sex_a}, {dx_a}; follow-up after {years:.1f} years",
        f"{sex_b} aged {age:.0f} with {dx_b}, {years:g} years later",
        f"{dx_a}, {t['sex']}, age {age:.0f}, in {years * 12:.0f} months",
        f"A {age:.0f} yo {sex_b}, {dx_b}: predict {years:g} yrs ahead",
        f"{dx} {t['sex']} {age:.0f}; +{years:g} years",
    ][form]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--output_dir", required=True, help="a trained brain bundle's output folder")
    ap.add_argument("--datalist", default=None, help="default: the simulated cohort under --output_dir")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=UserWarning)
    out = Path(args.output_dir)
    datalist = Path(args.datalist) if args.datalist else next((out / "data").glob("*/datalist.json"))
    ae = load_autoencoder(out / "models" / "model_autoencoder.pt").eval()
    net = load_diffusion(out / "models" / "model.pt").eval()
    te = build_text_encoder("minilm")
    ds = LongitudinalDataset(datalist, data_list_key="test", load_ground_truth=True)
    templates: dict = {}
    for i in range(len(ds)):
        item = ds[i]
        templates.setdefault(item["subject"], item)
    tm = list(templates.values())
    plain = lambda x: convert_to_tensor(x, dtype=torch.float32, track_meta=False)  # noqa: E731
    src = torch.stack([plain(t["source"]) for t in tm])
    region = torch.stack([plain(t["source_ventricles"]) for t in tm])
    samplers = {p: IGGSampler(ae, net, te, progress=False, parse_instructions=p) for p in (True, False)}

    def run(mode: str, dx: str, years: float, form: int = 0, seed: int = 7) -> np.ndarray:
        texts = [instruction(t, dx, years, form) for t in tm]
        cov = [{"age": t["age"], "sex": t["sex"], "diagnosis": dx, "interval_years": years} for t in tm]
        sampler = samplers[mode != "text_noparse"]
        g = torch.Generator().manual_seed(seed)
        res = sampler.sample(src, texts if mode != "covariates" else None, cov if mode in ("covariates", "both")
                             else None, num_samples=args.samples, num_inference_steps=args.steps, generator=g)
        r = region_expansion(res.detjac[:, -1], region[res.template_index])
        return r.reshape(len(tm), args.samples).mean(1).numpy()

    print(f"{len(tm)} held-out templates, {args.samples} samples each, DDIM-{args.steps}; mean ventricular DetJac")
    table = {m: {c: float(run(m, *c).mean()) for c in CELLS} for m in ("text", "text_noparse", "covariates", "both")}
    print("| conditioning | " + " | ".join(f"{d}, {y:g} y" for d, y in CELLS) + " |\n|---|---|---|")
    for m, row in table.items():
        print(f"| {m} | " + " | ".join(f"{row[c]:.3f}" for c in CELLS) + " |")
    for mode in ("text", "text_noparse"):
        para = {c: [float(run(mode, *c, form=k).mean()) for k in range(5)] for c in CELLS}
        spread = {c: max(v) - min(v) for c, v in para.items()}
        print(f"paraphrases ({mode}): " + "; ".join(
            f"{d} {y:g} y: {', '.join(f'{x:.3f}' for x in para[(d, y)])} (spread {spread[(d, y)]:.4f})"
            for d, y in CELLS))
    grids = {}
    for mode in ("text", "text_noparse", "both"):
        grids[mode] = {dx: np.stack([run(mode, dx, d, seed=11) for d in DOSES]) for dx in ("CN", "AD")}
        g = grids[mode]
        rho = {dx: spearman(np.repeat(DOSES, len(tm)), g[dx].reshape(-1)) for dx in g}
        print(f"dose grid ({mode}): rho CN {rho['CN']:.3f}, AD {rho['AD']:.3f}; AD > CN "
              f"{100 * float((g['AD'] > g['CN']).mean()):.0f} %; means CN "
              f"{', '.join(f'{x:.3f}' for x in g['CN'].mean(1))}; AD {', '.join(f'{x:.3f}' for x in g['AD'].mean(1))}")
    diff = max(float(np.abs(grids["text"][dx].mean(1) - grids["both"][dx].mean(1)).max()) for dx in ("CN", "AD"))
    print(f"largest |text only - both| of a per-interval mean: {diff:.4f}")

    def effect(m: str) -> float:
        return table[m][CELLS[1]] - table[m][CELLS[0]]

    print(f"share of the (AD 5 y - CN 0.5 y) effect carried by the text pathway alone (parser off): "
          f"{effect('text_noparse') / effect('both'):.3f}")


if __name__ == "__main__":
    main()

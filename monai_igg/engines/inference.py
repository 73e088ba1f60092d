"""Inference of the bundles: a MONAI ``SupervisedEvaluator`` that samples geodesic futures of templates.

- :func:`inference_items` resolves the inputs (explicit items, one ``--template``, or a datalist split) and
  their covariates (flags > the entry's own > parsed from the instruction);
- :class:`InferenceDataset`, :func:`list_collate` and :class:`IGGPrepareBatch` feed them to the evaluator;
- :class:`IGGInferer` is a MONAI ``Inferer`` around :class:`~monai_igg.engines.sampler.IGGSampler`;
- :class:`IGGSampleWriter` writes NIfTI / PNG / GIF sequences, DetJac maps, confidence maps and a
  ``summary.json``;
- :func:`build_text_encoder` makes the text encoder by name;
- :func:`read_instruction` reads ``--instruction_file`` (text that is never evaluated as code);
- :func:`log_step` logs a step that may take a while.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.config import PathLike
from monai.inferers import Inferer
from torch import nn

from monai_igg.engines.sample_writer import IGGSampleWriter  # re-exported: the bundles name it here
from monai_igg.networks.covariates import covariate_keys

__all__ = [
    "log_step",
    "read_instruction",
    "build_text_encoder",
    "inference_items",
    "InferenceDataset",
    "list_collate",
    "IGGPrepareBatch",
    "IGGInferer",
    "load_band_calibration",
    "IGGSampleWriter",
]

logger = logging.getLogger(__name__)


@contextmanager
def log_step(what: str, threshold_s: float = 2.0, log: logging.Logger | None = None) -> Iterator[None]:
    """Log the start of a step that may take a while, and its duration when it took ``threshold_s`` or more.

    A run that goes quiet for minutes looks hung; one line before the wait says what it waits for.

    Args:
        what: the step, e.g. ``"loading the text encoder 'minilm'"``.
        threshold_s: the shortest duration that is logged at the end.
        log: the logger (default: this module's).
    """
    log = logger if log is None else log
    log.info(f"{what} ...")
    t0 = time.perf_counter()
    yield
    took = time.perf_counter() - t0
    if took >= threshold_s:
        log.info(f"{what}: done in {took:.1f} s")


def read_instruction(instruction: str | None, instruction_file: PathLike | None = None) -> str | None:
    """The instruction of an inference run: the content of ``instruction_file`` when given, else ``instruction``.

    MONAI's config parser evaluates an override that begins with ``$`` as Python; text read from a file is never
    evaluated, so ``--instruction_file`` is the way to pass text that comes from elsewhere.

    Args:
        instruction: the ``--instruction`` text (None: none).
        instruction_file: a UTF-8 text file (its surrounding white space is dropped).

    Returns:
        the instruction, or None.

    Raises:
        BundleInputError: the file cannot be read as UTF-8 text.
    """
    from monai_igg.engines.checks import BundleInputError

    if instruction_file is None:
        return instruction
    path = Path(instruction_file)
    try:
        return path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise BundleInputError(
            f"--instruction_file '{path}' cannot be read as UTF-8 text ({type(e).__name__}); give a text file."
        ) from e


def build_text_encoder(name: str | None = "minilm", device: Any = "cpu", **kwargs: Any):
    """A text encoder by name: ``"minilm"`` (offline, default), ``"clip"`` (``model_name_or_path=``),
    ``"precomputed"`` (``path=``) or ``None`` / ``"none"`` (every instruction is the null text).

    Raises:
        ValueError: unknown name.
    """
    from monai_igg.networks.text import CLIPTextEncoder, MiniLMTextEncoder, PrecomputedTextEncoder

    key = "none" if name is None else str(name).lower()
    if key == "none":
        return None
    if key not in ("minilm", "clip", "precomputed"):
        raise ValueError(f"text encoder must be 'minilm', 'clip', 'precomputed' or None, got {name!r}.")
    with log_step(f"loading the text encoder {key!r}"):
        if key == "minilm":
            return MiniLMTextEncoder(device=device, **kwargs)
        if key == "clip":
            return CLIPTextEncoder(device=device, **kwargs)
        return PrecomputedTextEncoder(**kwargs)


_COVARIATE_KEYS = {task: covariate_keys(task) for task in ("brain", "plant")}  # owner: networks.covariates


def _item_name(entry: Mapping[str, Any], index: int) -> str:
    parts = [f"{index:03d}"]
    for key in ("subject", "session_target"):
        if entry.get(key) not in (None, ""):
            parts.append(str(entry[key]))
    name = "_".join(parts)
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in name)


def inference_items(
    datalist: PathLike | None = None,
    data_list_key: str = "test",
    task: str = "brain",
    template: PathLike | None = None,
    instruction: str | None = None,
    covariates: Mapping[str, Any] | None = None,
    items: Sequence[Mapping[str, Any]] | None = None,
    max_items: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    parse_instructions: bool = True,
) -> list[dict[str, Any]]:
    """The (template, instruction, covariates) inputs of an inference run.

    Covariates of each input, highest priority first: ``overrides`` (the bundle's ``--interval_years``,
    ``--age``, ``--sex``, ``--diagnosis`` / ``--interval_hours`` flags; None = not given), the input's own
    keys (``covariates``, datalist metadata), then what :func:`monai_igg.transforms.parse_instruction`
    reads from its instruction text (``parse_instructions``), so that an instruction typed alone sets the
    covariates the model was trained on.

    Precedence: ``items`` (a list of dicts with ``source`` and optional ``text`` and covariate keys),
    then one ``template`` (with ``instruction`` and ``covariates``), then the ``data_list_key`` split of
    ``datalist`` (its real instructions and covariates; the targets are not used).

    Args:
        datalist: datalist JSON.
        data_list_key: split used from the datalist.
        task: ``"brain"`` or ``"plant"`` (selects the covariate keys and the instruction wording).
        template: one template image (NIfTI; a label PNG for plants).
        instruction: its instruction (None: built from ``covariates`` when they are complete, else null).
        covariates: e.g. ``{"age": 72, "sex": "F", "diagnosis": "AD", "interval_years": 4}``.
        items: explicit inputs.
        max_items: keep the first N.
        overrides: covariates applied to every input (None values are ignored).
        parse_instructions: fill missing covariates from the instruction text.

    Returns:
        list of dicts with ``source`` (path), ``text``, ``covariates`` (dict), ``name`` and the other keys.

    Raises:
        FileNotFoundError: a missing template file.
        ValueError: no input at all (zero templates; the message names the datalist and list), or an item
            without ``source``.
    """
    from monai_igg.data.datalist import load_longitudinal_datalist
    from monai_igg.data.dataset import build_text
    from monai_igg.engines.checks import as_bool
    from monai_igg.transforms.instruction_parser import merge_covariates, parse_instruction

    parse_instructions = as_bool(parse_instructions, "parse_instructions")
    if items is not None:
        raw = [dict(i) for i in items]
    elif template is not None:
        raw = [{"source": str(template), **dict(covariates or {})}]
        if instruction is not None:
            raw[0]["text"] = instruction
    elif datalist is not None:
        raw = load_longitudinal_datalist(datalist, data_list_key=data_list_key, task=task, check_files=False)
    else:
        raise ValueError("inference needs inputs: set --template (and --instruction), --items or --datalist.")
    if max_items is not None:
        raw = raw[: int(max_items)]
    out = []
    keys = _COVARIATE_KEYS[task]
    for i, e in enumerate(raw):
        if not e.get("source"):
            raise ValueError(f"inference input [{i}] has no 'source' (template image) key: {e}.")
        if not Path(e["source"]).is_file():
            raise FileNotFoundError(f"inference input [{i}]: template '{e['source']}' does not exist.")
        e = dict(e)
        flags = {k: v for k, v in dict(overrides or {}).items() if v is not None}
        unknown = sorted(set(flags) - set(keys))
        if unknown:
            raise ValueError(f"unknown covariate override(s) {unknown} for task {task!r}; known: {list(keys)}.")
        explicit = {k: e[k] for k in keys if e.get(k) is not None}
        parsed = parse_instruction(e["text"], task=task) if parse_instructions and e.get("text") else {}
        e.update(merge_covariates(merge_covariates(parsed, explicit), flags))
        if not e.get("text"):
            try:
                e["text"] = build_text(e, task=task)
            except (KeyError, ValueError):
                e["text"] = ""  # incomplete metadata: the null instruction (covariate tokens still apply)
        e["covariates"] = {k: e[k] for k in keys if e.get(k) is not None}
        e.setdefault("name", _item_name(e, i))
        out.append(e)
    if not out:
        origin = "the given items" if items is not None else f"datalist '{datalist}', list {data_list_key!r}"
        cut = f" after max_items={max_items}" if max_items is not None else ""
        raise ValueError(f"no inference inputs found: zero templates in {origin}{cut}.")
    return out


def _load_template(path: PathLike, task: str) -> torch.Tensor:
    """A template image ``(C, *S)``: a MONAI-readable image (brain), or an RGB label PNG in [0, 1] (plant)."""
    from monai.data import MetaTensor

    from monai_igg.data.io import load_image

    if task == "plant":
        from PIL import Image

        rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
        img = MetaTensor(torch.from_numpy(np.moveaxis(rgb, -1, 0).copy()))
        img.meta["filename_or_obj"] = str(path)
        return img
    return load_image(path)


class InferenceDataset(torch.utils.data.Dataset):
    """Loads the template of each :func:`inference_items` entry (``source`` becomes a ``(C, *S)`` MetaTensor).

    Args:
        items: the entries.
        task: ``"brain"`` or ``"plant"``.
        transform: optional callable applied to each loaded dict (e.g. a MONAI ``Resized``).
        value_range: the intensity range the model was trained on (``inference_data_format``); None: not checked.
        intensity: what to do with a template outside it: ``"normalise"`` (rescale min-max onto it) or
            ``"refuse"`` (see :func:`monai_igg.engines.checks.fit_intensity`).
    """

    def __init__(
        self, items: Sequence[Mapping[str, Any]], task: str = "brain", transform: Any = None,
        value_range: Sequence[float] | None = None, intensity: str = "normalise",
    ) -> None:
        self.items = [dict(i) for i in items]
        self.task = task
        self.transform = transform
        self.value_range = None if value_range is None else (float(value_range[0]), float(value_range[1]))
        self.intensity = intensity

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        from monai_igg.engines.checks import fit_intensity

        d = dict(self.items[index])
        d["source_path"] = str(d["source"])
        d["source"] = _load_template(d["source"], self.task)
        if self.value_range is not None:
            # the bundles' pre-flight check has logged the rescale already, before any model was loaded
            d["source"], original = fit_intensity(d["source"], self.value_range, self.intensity, d["source_path"])
            if original is not None:
                logger.debug(f"template '{d['source_path']}' rescaled from [{original[0]:g}, {original[1]:g}].")
        if self.transform is not None:
            d = self.transform(d)
        return d


def list_collate(batch: list) -> list:
    """``collate_fn`` that keeps a batch as the list of its items (they carry strings and dicts)."""
    return list(batch)


class IGGPrepareBatch:
    """``prepare_batch`` for a MONAI ``SupervisedEvaluator`` over :class:`InferenceDataset` batches.

    Returns ``(templates (M, C, *S), None, (), {"texts": [...], "covariates": [...]})``; the evaluator
    calls ``inferer(templates, network, texts=..., covariates=...)``.
    """

    def __call__(
        self,
        batchdata: Sequence[Mapping[str, Any]],
        device: Any = None,
        non_blocking: bool = False,
        **kwargs: Any,
    ):
        items = list(batchdata)
        src = [i["source"].as_tensor() if hasattr(i["source"], "as_tensor") else i["source"] for i in items]
        shapes = {tuple(s.shape) for s in src}
        if len(shapes) != 1:
            names = [i.get("name") for i in items]
            raise ValueError(f"templates of one batch must share a shape, got {sorted(shapes)} for {names}.")
        templates = torch.stack(src).to(device=device, dtype=torch.float32, non_blocking=non_blocking)
        covs = [dict(i.get("covariates") or {}) for i in items]
        return templates, None, (), {"texts": [str(i.get("text") or "") for i in items], "covariates": covs}


def load_band_calibration(model_dir: PathLike) -> Any:
    """The band calibration beside a model's weights (``model_dir/band_calibration.json``, written by the bundles'
    ``evaluate``), or None with a log line when there is none.

    Raises:
        ValueError: a file that is not a band calibration (naming it).
    """
    from monai_igg.metrics.calibration import BandCalibration

    path = Path(model_dir) / "band_calibration.json"
    if not path.is_file():
        logger.info("no band calibration in %s: the confidence band is the raw mean -/+ 2 std", model_dir)
        return None
    cal = BandCalibration.load(path)
    logger.info("band calibration %s: fit on %d validation pairs, 2 sd -> %.2f sd", path, cal.num_pairs,
                cal.half_width(2.0))
    return cal


class IGGInferer(Inferer):
    """MONAI ``Inferer`` that samples IGG sequences: ``inferer(templates, diffusion, texts, covariates)``.

    Args:
        autoencoder: the trained stage-1 model.
        text_encoder: text encoder (None: instructions must be empty).
        scheduler: a MONAI scheduler (default DDIM matching the diffusion model).
        num_samples: sequences per template.
        image_scale, text_scale: dual-guidance scales.
        num_inference_steps: denoising steps.
        confidence_samples: samples of the confidence band per template (0: no band).
        confidence_batch_size: samples generated at once for the band.
        batch_size: samples denoised together.
        seed: seed of the sampling noise (each call advances it, so batches differ).
        progress: a progress bar of the denoising steps (and of the confidence band's batches); ``true`` /
            ``false`` strings are read strictly.
        parse_instructions: let the sampler fill missing covariates from the instruction texts.
        calibration: the model's :class:`~monai_igg.metrics.BandCalibration` (see :func:`load_band_calibration`):
            the confidence band's width that covered the nominal fraction on the validation split; None: the raw
            ``mean -/+ 2 std``.

    Returns (``__call__``): dict with ``"samples"`` (:class:`~monai_igg.engines.sampler.IGGSample`, M *
    num_samples rows) and ``"confidence"`` (list of M :class:`ConfidenceBand`, or None).
    """

    def __init__(
        self,
        autoencoder: nn.Module,
        text_encoder: Any = None,
        scheduler: Any = None,
        num_samples: int = 4,
        image_scale: float = 1.0,
        text_scale: float = 1.0,
        num_inference_steps: int | None = 50,
        confidence_samples: int = 0,
        confidence_batch_size: int = 50,
        batch_size: int | None = None,
        seed: int = 0,
        progress: bool = True,
        parse_instructions: bool = True,
        calibration: Any = None,
    ) -> None:
        from monai_igg.engines.checks import as_bool

        super().__init__()
        if num_samples < 1 or confidence_samples < 0:
            raise ValueError(
                f"num_samples must be >= 1 and confidence_samples >= 0, got {num_samples}, "
                f"{confidence_samples}."
            )
        self.autoencoder = autoencoder
        self.text_encoder = text_encoder
        self.scheduler = scheduler
        self.num_samples = int(num_samples)
        self.image_scale, self.text_scale = float(image_scale), float(text_scale)
        self.num_inference_steps = num_inference_steps
        self.confidence_samples = int(confidence_samples)
        self.confidence_batch_size = int(confidence_batch_size)
        self.batch_size = batch_size
        self.seed = int(seed)
        self.progress = as_bool(progress, "sampling_progress")
        self.parse_instructions = as_bool(parse_instructions, "parse_instructions")
        self.calibration = calibration
        self._calls = 0
        self._sampler = None

    def sampler(self, network: nn.Module, device: Any):
        from monai_igg.engines.sampler import IGGSampler

        if self._sampler is None or self._sampler.diffusion is not network:
            self._sampler = IGGSampler(
                self.autoencoder.to(device).eval(),
                network,
                self.text_encoder,
                scheduler=self.scheduler,
                device=device,
                progress=self.progress,
                parse_instructions=self.parse_instructions,
                calibration=self.calibration,
            )
        return self._sampler

    def __call__(
        self,
        inputs: torch.Tensor,
        network: nn.Module,
        *args: Any,
        texts: Any = None,
        covariates: Any = None,
        **kwargs: Any,
    ) -> dict[str, Any]:
        sampler = self.sampler(network, inputs.device)
        if self.text_encoder is None and texts is not None:
            # no text encoder configured: every instruction is the null text (covariate tokens still apply)
            texts = None
        if getattr(network, "covariate_embedding", None) is None:
            covariates = None  # a model trained without covariate tokens
        gen = torch.Generator(device=inputs.device).manual_seed(self.seed + self._calls)
        self._calls += 1
        samples = sampler.sample(
            inputs,
            texts,
            covariates,
            num_samples=self.num_samples,
            image_scale=self.image_scale,
            text_scale=self.text_scale,
            num_inference_steps=self.num_inference_steps,
            generator=gen,
            batch_size=self.batch_size,
        )
        bands = None
        if self.confidence_samples > 0:
            texts_l = [texts] * inputs.shape[0] if isinstance(texts, str) or texts is None else list(texts)
            covs = list(covariates) if isinstance(covariates, Sequence) else [covariates] * inputs.shape[0]
            bands = [
                sampler.confidence(
                    inputs[m : m + 1],
                    texts_l[m],
                    [covs[m]] if covs[m] is not None else None,
                    num_samples=self.confidence_samples,
                    batch_size=self.confidence_batch_size,
                    image_scale=self.image_scale,
                    text_scale=self.text_scale,
                    num_inference_steps=self.num_inference_steps,
                    generator=gen,
                )
                for m in range(inputs.shape[0])
            ]
        return {"samples": samples, "confidence": bands}

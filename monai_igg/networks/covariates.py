"""Covariates: the one owner of the covariate specs, their keys per task and their tokens.

A covariate (interval, age, sex, diagnosis; the growth interval of a plant) is described once, by a
:class:`CovariateSpec`: its key in a datalist entry, continuous or categorical, its normalisation or its
categories. Everything that turns covariates into numbers reads the specs from here:

- :class:`CovariateEmbedding`: one conditioning token per covariate for the diffusion network; a missing
  value (``None``, NaN, an absent key) gives that covariate's learned null token, so a partly known subject
  is still usable, and a model built with ``covariates=None`` has no covariate tokens at all;
- :func:`covariates_to_tensor`: any accepted form -> ``(B, K)`` (category indices, NaN = missing);
- :func:`covariate_specs` / :func:`covariate_keys`: the specs and keys of a task (``"brain"``, ``"plant"``),
  used by the datasets (:func:`monai_igg.data.encode_covariates`), the bundles and the inference glue;
- :data:`COVARIATE_BOUNDS` / :func:`check_covariate`: the physically plausible range of the ages and intervals,
  the one place the datalist reader, the OASIS converter, the instruction parser and the sampler take it from.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = [
    "CovariateSpec",
    "CovariateEmbedding",
    "covariates_to_tensor",
    "DEFAULT_COVARIATES",
    "PLANT_COVARIATES",
    "covariate_specs",
    "covariate_keys",
    "MAX_AGE_YEARS",
    "MAX_INTERVAL_YEARS",
    "HOURS_PER_YEAR",
    "COVARIATE_BOUNDS",
    "check_covariate",
]

# --------------------------------------------------------------------------------------------------
# plausible values
# --------------------------------------------------------------------------------------------------
#: the oldest plausible age: no person has been documented beyond about 122 years.
MAX_AGE_YEARS = 130.0
#: the longest plausible interval between two scans of one subject: no follow-up outlasts a lifespan.
MAX_INTERVAL_YEARS = MAX_AGE_YEARS
HOURS_PER_YEAR = 24.0 * 365.25
#: ``name -> (minimum, maximum, unit)`` of the continuous covariates whose values have a physical meaning;
#: the datalist reader, the OASIS converter, the instruction parser, :func:`covariates_to_tensor` and the
#: sampler all check against this table, so that an impossible age or interval is refused where it enters.
COVARIATE_BOUNDS: dict[str, tuple[float, float, str]] = {
    "age": (0.0, MAX_AGE_YEARS, "years"),
    "interval_years": (0.0, MAX_INTERVAL_YEARS, "years"),
    "interval_hours": (0.0, MAX_INTERVAL_YEARS * HOURS_PER_YEAR, "hours"),
}


def _expected(name: str) -> str:
    if name not in COVARIATE_BOUNDS:
        return "finite"
    lo, hi, unit = COVARIATE_BOUNDS[name]
    extra = f" ({hi / HOURS_PER_YEAR:g} years)" if unit == "hours" else ""
    return f">= {lo:g} and <= {hi:g} {unit}{extra}"


def check_covariate(name: str, value: Any, where: str = "covariate ") -> float:
    """Return a given (not missing) covariate value as a float, refusing what cannot be a value of ``name``.

    A bool is not a number here (``True`` would silently be an age of 1); a covariate listed in
    :data:`COVARIATE_BOUNDS` must lie in its range, any other must be finite.

    Args:
        name: the covariate's key, e.g. ``"age"``.
        value: a number, a numeric string or a 0-d tensor / array.
        where: the start of the message (the file and entry, or ``"covariate "``).

    Returns:
        the value as a float.

    Raises:
        ValueError: a bool, not a number, NaN / inf, or outside the covariate's range; the message names
            ``name``, the range and the value given.
    """
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    elif isinstance(value, (np.ndarray, np.generic)) and value.size == 1:
        value = value.item()
    if isinstance(value, bool):
        raise ValueError(f"{where}{name!r} must be a number, got {value!r} (a bool is not a number).")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}{name!r} must be a number, got {value!r}.") from None
    lo, hi, _ = COVARIATE_BOUNDS.get(name, (-math.inf, math.inf, ""))
    if not (math.isfinite(x) and lo <= x <= hi):
        raise ValueError(f"{where}{name!r} must be {_expected(name)}, got {value!r}.")
    return x


# --------------------------------------------------------------------------------------------------
# specs and tokens
# --------------------------------------------------------------------------------------------------
@dataclass
class CovariateSpec:
    """One numeric covariate that becomes one conditioning token.

    Args:
        name: key in a covariate mapping (e.g. ``"interval_years"``); also the order in a ``(B, K)`` tensor.
        kind: ``"continuous"`` (Fourier features of ``(x - center) / scale`` -> MLP) or ``"categorical"``.
        center, scale: normalisation of a continuous value.
        categories: labels of a categorical covariate; a value may be the label or its integer index.
        aliases: other keys accepted for this covariate in a mapping (e.g. ``("interval",)``).
    """

    name: str
    kind: str = "continuous"
    center: float = 0.0
    scale: float = 1.0
    categories: tuple[str, ...] = ()
    aliases: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.kind not in ("continuous", "categorical"):
            raise ValueError(
                f"kind of covariate {self.name!r} must be 'continuous' or 'categorical', got {self.kind!r}."
            )
        if self.kind == "categorical" and len(self.categories) < 1:
            raise ValueError(f"categorical covariate {self.name!r} needs categories.")
        if self.kind == "continuous" and not self.scale > 0:
            raise ValueError(f"scale of covariate {self.name!r} must be > 0, got {self.scale}.")
        self.categories = tuple(str(c) for c in self.categories)
        self.aliases = tuple(self.aliases)

    @classmethod
    def from_any(cls, spec: CovariateSpec | Mapping[str, Any]) -> CovariateSpec:
        return spec if isinstance(spec, CovariateSpec) else cls(**dict(spec))

    def encode_value(self, value: Any) -> float:
        """A raw value -> float (category index for a categorical); ``None`` / NaN -> NaN (missing).

        Raises:
            ValueError: an unknown category or index, a bool, or a continuous value that is not a number, is
                infinite or lies outside its range in :data:`COVARIATE_BOUNDS` (see :func:`check_covariate`).
        """
        if value is None:
            return math.nan
        if isinstance(value, torch.Tensor):
            value = value.item()
        if isinstance(value, np.generic):
            value = value.item()
        if self.kind == "categorical":
            if isinstance(value, bool):  # True would silently be index 1, the second category
                raise ValueError(f"covariate {self.name!r}: got {value!r}; a bool is not a category (nor its index).")
            if isinstance(value, str):
                if value.strip() == "":
                    return math.nan
                lowered = [c.lower() for c in self.categories]
                if value.lower() not in lowered:
                    raise ValueError(
                        f"covariate {self.name!r}: unknown category {value!r}, expected {self.categories}."
                    )
                return float(lowered.index(value.lower()))
            v = float(value)
            if math.isnan(v):
                return v
            if v != int(v) or not 0 <= v < len(self.categories):
                raise ValueError(
                    f"covariate {self.name!r}: index {value!r} outside 0..{len(self.categories) - 1}."
                )
            return v
        if isinstance(value, str):
            if value.strip() == "":
                return math.nan
            try:
                if math.isnan(float(value)):
                    return math.nan
            except ValueError as err:
                raise ValueError(f"covariate {self.name!r}: {value!r} is not a number.") from err
        elif isinstance(value, float) and math.isnan(value):
            return math.nan
        return check_covariate(self.name, value)  # refuses a bool, inf and values outside COVARIATE_BOUNDS


#: interval (years), age (years), sex, diagnosis — the brain covariates of the data issue.
DEFAULT_COVARIATES: tuple[CovariateSpec, ...] = (
    CovariateSpec("interval_years", "continuous", center=0.0, scale=5.0, aliases=("interval",)),
    CovariateSpec("age", "continuous", center=75.0, scale=10.0),
    CovariateSpec("sex", "categorical", categories=("F", "M")),
    CovariateSpec("diagnosis", "categorical", categories=("CN", "MCI", "AD")),
)


#: the growth interval of a plant, in hours (Komatsuna sessions are hours apart; 48 h is a typical interval).
PLANT_COVARIATES: tuple[CovariateSpec, ...] = (
    CovariateSpec("interval_hours", "continuous", center=0.0, scale=48.0, aliases=("interval",)),
)

_TASK_SPECS: dict[str, tuple[CovariateSpec, ...]] = {"brain": DEFAULT_COVARIATES, "plant": PLANT_COVARIATES}


def covariate_specs(task: str = "brain") -> tuple[CovariateSpec, ...]:
    """The covariate specs of a task, in token order.

    Raises:
        ValueError: a task other than ``"brain"`` or ``"plant"``.
    """
    if task not in _TASK_SPECS:
        raise ValueError(f"`task` must be one of {sorted(_TASK_SPECS)}, got {task!r}.")
    return _TASK_SPECS[task]


def covariate_keys(task: str = "brain") -> tuple[str, ...]:
    """The datalist keys of a task's covariates, e.g. ``("interval_years", "age", "sex", "diagnosis")``."""
    return tuple(s.name for s in covariate_specs(task))


def covariates_to_tensor(specs: Sequence[CovariateSpec | Mapping[str, Any]], covariates: Any, batch_size: int,
                         device: Any = None) -> torch.Tensor:
    """Covariates in any accepted form -> ``(B, K)`` float (category indices; NaN = missing).

    Args:
        specs: the covariate specs, in column order.
        covariates: ``None`` (all missing), a ``(B, K)`` / ``(K,)`` tensor or array in spec order, a
            mapping ``name -> values (B,)`` or scalar, or a sequence of ``B`` mappings.
        batch_size: B.

    Returns:
        ``(batch_size, len(specs))`` float32 tensor on ``device``.

    Raises:
        ValueError: wrong shape, wrong batch length, unknown category, an unknown key, a bool, or a value
            outside the range of :data:`COVARIATE_BOUNDS` (an age of 300, an interval of -2 or inf).
    """
    specs = [CovariateSpec.from_any(x) for x in specs]
    k = len(specs)
    if covariates is None:
        return torch.full((batch_size, k), math.nan, device=device)
    if isinstance(covariates, (torch.Tensor, np.ndarray)):
        t = torch.as_tensor(covariates, dtype=torch.float32, device=device)
        if t.ndim == 1:
            t = t[None].expand(batch_size, -1)
        if t.ndim != 2 or t.shape[1] != k or t.shape[0] not in (1, batch_size):
            raise ValueError(
                f"covariates tensor must be (B, K) = ({batch_size}, {k}) in the order "
                f"{[s.name for s in specs]}, got shape {tuple(t.shape)}."
            )
        if covariates.dtype in (torch.bool, np.dtype(bool)):
            raise ValueError("covariates tensor is boolean; give numbers (category indices, ages, intervals).")
        t = t.expand(batch_size, -1).clone()
        for j, s in enumerate(specs):
            col = t[:, j]
            if s.kind == "categorical":
                bad = ~torch.isnan(col) & ((col != col.round()) | (col < 0) | (col >= len(s.categories)))
                if bad.any():
                    raise ValueError(f"covariate {s.name!r}: indices outside 0..{len(s.categories) - 1}.")
            else:
                given = col[~torch.isnan(col)]  # NaN = missing
                lo, hi, _ = COVARIATE_BOUNDS.get(s.name, (-math.inf, math.inf, ""))
                bad = given[~torch.isfinite(given) | (given < lo) | (given > hi)]
                if bad.numel():
                    check_covariate(s.name, float(bad[0]))  # raises, naming the first bad value
        return t
    if isinstance(covariates, Mapping):
        known = {s.name for s in specs} | {a for s in specs for a in s.aliases}
        unknown = [key for key in covariates if key not in known]
        if unknown:
            raise ValueError(f"covariates has unknown keys {unknown}; known: {sorted(known)}.")
        out = torch.full((batch_size, k), math.nan)
        for j, s in enumerate(specs):
            key = next((n for n in (s.name, *s.aliases) if n in covariates), None)
            if key is None:
                continue
            values = covariates[key]
            if isinstance(values, (torch.Tensor, np.ndarray)):
                values = list(np.asarray(values.detach().cpu() if isinstance(values, torch.Tensor) else values)
                              .reshape(-1))
            elif isinstance(values, (str, int, float)) or values is None:
                values = [values]
            values = list(values)
            if len(values) == 1:
                values = values * batch_size
            if len(values) != batch_size:
                raise ValueError(f"covariate {s.name!r} has {len(values)} values for batch size {batch_size}.")
            out[:, j] = torch.tensor([s.encode_value(v) for v in values])
        return out.to(device)
    if isinstance(covariates, Sequence) and all(isinstance(c, Mapping) for c in covariates):
        if len(covariates) != batch_size:
            raise ValueError(f"covariates has {len(covariates)} entries for batch size {batch_size}.")
        rows = [covariates_to_tensor(specs, c, 1) for c in covariates]
        return torch.cat(rows).to(device)
    raise ValueError(f"covariates of type {type(covariates).__name__} not understood.")


class CovariateEmbedding(nn.Module):
    """Numeric covariates -> one token each ``(B, K, embed_dim)``; missing values -> learned null tokens.

    A continuous value ``u = (x - center) / scale`` becomes ``[u, sin(2^k pi u / R), cos(2^k pi u / R)]``
    for ``k < num_frequencies`` (``R = frequency_range``; the raw ``u`` keeps monotone trends easy to
    represent), passed through ``Linear -> SiLU -> Linear``. A categorical value indexes an
    ``nn.Embedding``. A missing value (NaN / ``None`` / absent key) gives that covariate's learned
    null token, so a partly known subject is still usable; :meth:`null_tokens` is the token set used
    when the whole text condition is dropped.

    Args:
        specs: the covariates (``CovariateSpec`` or dicts of its fields), in token order.
        embed_dim: token dimension (the diffusion network's ``cross_attention_dim``).
        num_frequencies: Fourier frequencies per continuous covariate.
        frequency_range: ``R`` above; values of ``|u|`` up to about ``R`` are resolved without aliasing.
        hidden_dim: MLP width (default ``embed_dim``).
    """

    def __init__(self, specs: Sequence[CovariateSpec | Mapping[str, Any]], embed_dim: int,
                 num_frequencies: int = 6, frequency_range: float = 4.0, hidden_dim: int | None = None):
        super().__init__()
        self.specs = [CovariateSpec.from_any(s) for s in specs]
        if len(self.specs) == 0:
            raise ValueError("specs must name at least one covariate (use covariates=None for none).")
        names = [s.name for s in self.specs]
        if len(set(names)) != len(names):
            raise ValueError(f"covariate names must be unique, got {names}.")
        if embed_dim < 1 or num_frequencies < 0 or frequency_range <= 0:
            raise ValueError(
                f"embed_dim >= 1, num_frequencies >= 0 and frequency_range > 0 required, got "
                f"{embed_dim}, {num_frequencies}, {frequency_range}."
            )
        self.embed_dim = int(embed_dim)
        hidden = int(hidden_dim or embed_dim)
        self.register_buffer(
            "frequencies", (2.0 ** torch.arange(num_frequencies, dtype=torch.float32)) * math.pi / frequency_range,
            persistent=False,
        )
        self.encoders = nn.ModuleList()
        for s in self.specs:
            if s.kind == "continuous":
                self.encoders.append(
                    nn.Sequential(nn.Linear(1 + 2 * num_frequencies, hidden), nn.SiLU(), nn.Linear(hidden, embed_dim))
                )
            else:
                self.encoders.append(nn.Embedding(len(s.categories), embed_dim))
        # missing-value tokens, one per covariate; small init keeps early training near "no information"
        self.null = nn.Parameter(torch.randn(len(self.specs), embed_dim) * 0.02)

    @property
    def num_tokens(self) -> int:
        return len(self.specs)

    def to_tensor(self, covariates: Any, batch_size: int, device: Any = None) -> torch.Tensor:
        """Covariates -> ``(B, K)`` float; see :func:`covariates_to_tensor`."""
        return covariates_to_tensor(self.specs, covariates, batch_size, device=device)

    def null_tokens(self, batch_size: int) -> torch.Tensor:
        """The all-missing tokens ``(B, K, embed_dim)`` (gradients reach :attr:`null`)."""
        return self.null[None].expand(batch_size, -1, -1)

    def forward(self, covariates: Any, batch_size: int | None = None) -> torch.Tensor:
        """Embed covariates.

        Args:
            covariates: any form accepted by :meth:`to_tensor` (a ``(B, K)`` tensor is used as is).
            batch_size: B; required unless ``covariates`` is a 2D tensor.

        Returns:
            tokens ``(B, K, embed_dim)``.
        """
        if batch_size is None:
            if not (isinstance(covariates, torch.Tensor) and covariates.ndim == 2):
                raise ValueError("batch_size is required unless covariates is a (B, K) tensor.")
            batch_size = covariates.shape[0]
        device = self.null.device
        x = self.to_tensor(covariates, batch_size, device=device).to(self.null.dtype)
        tokens = []
        for j, (s, enc) in enumerate(zip(self.specs, self.encoders)):
            col = x[:, j]
            missing = torch.isnan(col)
            filled = torch.where(missing, torch.zeros_like(col), col)
            if s.kind == "continuous":
                u = ((filled - s.center) / s.scale)[:, None]
                ang = u * self.frequencies.to(u.dtype)
                tok = enc(torch.cat([u, torch.sin(ang), torch.cos(ang)], dim=1))
            else:
                tok = enc(filled.long())
            tokens.append(torch.where(missing[:, None], self.null[j].expand_as(tok), tok))
        return torch.stack(tokens, dim=1)

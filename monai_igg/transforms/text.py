"""Text instructions built from metadata: a template description followed by the requested progression.

The wording lives in configuration (``instruction_templates.json`` beside this module, or a
user dict / JSON file with the same structure), never in code::

    {"brain": {"description": "{age:.0f}-year-old {sex}, {diagnosis}",
               "progression": "follow-up after {interval_years:.1f} years",
               "separator": "; ",
               "value_maps": {"sex": {"F": "female", "M": "male"}},
               "strict_fields": ["sex"]}}

Every ``str.format`` placeholder is a required metadata field. ``value_maps`` translate raw
labels (case-insensitive); a field in ``strict_fields`` must be one of its map's labels.
"""

from __future__ import annotations

import json
import math
import os
import string
from collections.abc import Hashable, Mapping
from copy import deepcopy
from pathlib import Path
from typing import Any

import torch
from monai.data import MetaTensor
from monai.transforms import MapTransform, Transform

__all__ = [
    "DEFAULT_INSTRUCTION_TEMPLATES",
    "load_instruction_templates",
    "template_fields",
    "BuildInstruction",
    "BuildInstructiond",
]

#: path of the packaged default wording.
DEFAULT_INSTRUCTION_TEMPLATES = Path(__file__).with_name("instruction_templates.json")

_TEMPLATE_KEYS = ("description", "progression")
_NUMERIC_TYPES = set("bcdoxXeEfFgGn%")


def load_instruction_templates(templates: Any = None) -> dict:
    """Load instruction templates.

    Args:
        templates: None (the packaged ``instruction_templates.json``), a path to a JSON file, a
            mapping ``{kind: template}`` or a single template mapping (with ``description`` /
            ``progression``), returned as ``{"custom": template}``.

    Returns:
        ``{kind: template}`` (a deep copy; keys starting with ``_`` are comments and dropped).

    Raises:
        FileNotFoundError: missing file. ValueError: malformed content.
    """
    if templates is None:
        templates = DEFAULT_INSTRUCTION_TEMPLATES
    if isinstance(templates, (str, os.PathLike)):
        path = Path(templates)
        if not path.is_file():
            raise FileNotFoundError(f"instruction templates file not found: {str(path)!r}.")
        try:
            templates = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ValueError(f"instruction templates file {str(path)!r} is not valid JSON: {e}.") from e
    if not isinstance(templates, Mapping):
        raise ValueError(f"templates must be None, a JSON path or a mapping, got {type(templates).__name__}.")
    if any(k in templates for k in _TEMPLATE_KEYS):
        templates = {"custom": templates}
    out = {str(k): deepcopy(dict(v)) for k, v in templates.items() if not str(k).startswith("_")}
    for kind, tpl in out.items():
        if not any(isinstance(tpl.get(k), str) for k in _TEMPLATE_KEYS):
            raise ValueError(f"template {kind!r} needs a 'description' and/or 'progression' string, got {tpl}.")
    return out


def template_fields(template: Mapping) -> list[str]:
    """Placeholder names of a template's description and progression, in order of appearance."""
    fields: list[str] = []
    for k in _TEMPLATE_KEYS:
        text = template.get(k)
        if not isinstance(text, str):
            continue
        for _, name, _, _ in string.Formatter().parse(text):
            if name is not None:
                if not name or not name.isidentifier():
                    raise ValueError(f"template {k!r} placeholders must be field names, got {{{name}}} in {text!r}.")
                if name not in fields:
                    fields.append(name)
    return fields


def _format_specs(template: Mapping) -> dict[str, str]:
    specs: dict[str, str] = {}
    for k in _TEMPLATE_KEYS:
        text = template.get(k)
        if isinstance(text, str):
            for _, name, spec, _ in string.Formatter().parse(text):
                if name:
                    specs.setdefault(name, spec or "")
    return specs


def _is_missing(value: Any) -> bool:
    if value is None:
        return True
    if isinstance(value, float) and math.isnan(value):
        return True
    return isinstance(value, str) and not value.strip()


def _scalar(value: Any) -> Any:
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return value.item()
    if hasattr(value, "item") and getattr(value, "size", 2) == 1:
        return value.item()
    return value


class BuildInstruction(Transform):
    """Build the text instruction of one sample from its metadata.

    Args:
        kind: which template of ``templates`` to use (``"brain"``, ``"plant"`` or a custom name;
            ignored when ``templates`` is a single template).
        templates: see :func:`load_instruction_templates`.

    Example::

        BuildInstruction("brain")({"age": 72, "sex": "F", "diagnosis": "MCI", "interval_years": 3.1})
        # '72-year-old female, mild cognitive impairment; follow-up after 3.1 years'
    """

    def __init__(self, kind: str = "brain", templates: Any = None) -> None:
        all_templates = load_instruction_templates(templates)
        if len(all_templates) == 1 and "custom" in all_templates:
            kind = "custom"
        if kind not in all_templates:
            raise ValueError(f"kind {kind!r} not in the instruction templates {sorted(all_templates)}.")
        self.kind = kind
        self.template = all_templates[kind]
        self.fields = template_fields(self.template)
        self._specs = _format_specs(self.template)
        maps = self.template.get("value_maps") or {}
        self.value_maps = {f: {str(k).lower(): str(v) for k, v in m.items()} for f, m in maps.items()}
        self.strict_fields = list(self.template.get("strict_fields") or [])
        for f in self.strict_fields:
            if f not in self.value_maps:
                raise ValueError(f"strict field {f!r} of template {kind!r} has no value map.")

    def _value(self, name: str, value: Any) -> Any:
        value = _scalar(value)
        vmap = self.value_maps.get(name)
        if vmap is not None and not isinstance(value, float):
            label = str(value).strip().lower()
            if label in vmap:
                return vmap[label]
            if name in self.strict_fields:
                raise ValueError(
                    f"unknown {name} label {value!r} for template {self.kind!r}; known labels: "
                    f"{sorted(set(self.template['value_maps'][name]))}."
                )
        spec = self._specs.get(name, "")
        if spec and spec[-1] in _NUMERIC_TYPES and not isinstance(value, (int, float)):
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(
                    f"field {name!r} must be numeric for format '{{{name}:{spec}}}', got {value!r}."
                ) from None
        if spec and spec[-1] in "bcdoxX" and isinstance(value, float):
            value = int(round(value))
        return value

    def __call__(self, metadata: Mapping) -> str:  # type: ignore[override]
        """Args: metadata: mapping with every field of the template.
        Returns: the instruction string.
        Raises: ValueError naming a missing field, an unknown strict label or a non-numeric value."""
        values = {}
        for name in self.fields:
            if name not in metadata or _is_missing(_scalar(metadata[name])):
                raise ValueError(
                    f"instruction template {self.kind!r} requires field {name!r}, which is missing "
                    f"(available: {sorted(map(str, metadata))})."
                )
            values[name] = self._value(name, metadata[name])
        parts = [self.template[k].format(**values) for k in _TEMPLATE_KEYS if isinstance(self.template.get(k), str)]
        return str(self.template.get("separator", " ")).join(p for p in parts if p)


class BuildInstructiond(MapTransform):
    """Dictionary version of :class:`BuildInstruction`: writes ``data[output_key]``.

    Fields are read from the data dictionary itself (datalist columns such as ``age``) and, when
    ``metadata_key`` is given, from ``data[metadata_key]`` (a dict, or a MetaTensor's ``meta``).

    Args:
        kind, templates: see :class:`BuildInstruction`.
        output_key: where the text goes.
        overwrite: when False an existing non-empty ``data[output_key]`` (e.g. a datalist's own
            ``text``) is kept.
        metadata_key: optional extra source of fields.
        allow_missing_keys: when True, a sample lacking fields gets no text instead of an error.
    """

    def __init__(
        self,
        kind: str = "brain",
        templates: Any = None,
        output_key: Hashable = "text",
        overwrite: bool = False,
        metadata_key: Hashable | None = None,
        allow_missing_keys: bool = False,
    ) -> None:
        self.builder = BuildInstruction(kind, templates)
        super().__init__(self.builder.fields or [output_key], allow_missing_keys)
        self.output_key = output_key
        self.overwrite = overwrite
        self.metadata_key = metadata_key

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        existing = d.get(self.output_key)
        if not self.overwrite and isinstance(existing, str) and existing.strip():
            return d
        fields: dict = {}
        if self.metadata_key is not None and self.metadata_key in d:
            extra = d[self.metadata_key]
            extra = extra.meta if isinstance(extra, MetaTensor) else extra
            if isinstance(extra, Mapping):
                fields.update(extra)
        fields.update({k: v for k, v in d.items() if isinstance(k, str)})
        try:
            d[self.output_key] = self.builder(fields)
        except ValueError:
            if self.allow_missing_keys and any(f not in fields or _is_missing(fields[f]) for f in self.builder.fields):
                return d
            raise
        return d

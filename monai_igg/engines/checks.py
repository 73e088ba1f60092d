"""Pre-flight checks that the bundle configs run in ``initialize``: fail before any model is loaded, naming the input.

- :func:`install_error_hook` (first in every ``initialize``): on the ``python -m monai.bundle`` command line, an
  input error ends in one line on stderr and exit code :data:`EXIT_INPUT_ERROR` instead of a chain of tracebacks
  (``--debug true`` keeps the tracebacks);
- :func:`check_config`: the merged config itself: a ``$``-prefixed value of a text input (which MONAI would run as
  Python), a key of a known section that nothing reads (a misspelt override), a boolean that is not
  ``true`` / ``false``;
- :func:`check_output_dir` (the output folder can be written; earlier outputs are kept unless ``overwrite``),
  :func:`check_files_exist`, :func:`check_datalist` (every file named by every split of a datalist exists),
  :func:`check_inference_inputs` (templates of the model's size, channels and intensity range; valid covariates)
  and :func:`check_checkpoint_config` (a weights file was trained with the configuration that built the network).

:class:`BundleInputError` is the error of an input that cannot be used; :func:`as_bool` reads a command-line
boolean strictly.
"""

from __future__ import annotations

import difflib
import inspect
import json
import logging
import os
import sys
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from monai.config import PathLike

__all__ = [
    "BundleInputError",
    "EXIT_INPUT_ERROR",
    "BOOLEAN_KEYS",
    "LITERAL_KEYS",
    "INTENSITY_MODES",
    "as_bool",
    "install_error_hook",
    "one_line_error",
    "check_config",
    "check_output_dir",
    "check_files_exist",
    "check_datalist",
    "check_inference_inputs",
    "fit_intensity",
    "check_checkpoint_config",
]

logger = logging.getLogger(__name__)

#: exit status of a bundle run refused for its input (``argparse`` uses 2 for a bad command line too)
EXIT_INPUT_ERROR = 2
#: config keys read as booleans by the bundles: ``true`` / ``false`` (any case) or a JSON bool, nothing else
BOOLEAN_KEYS = (
    "debug",
    "overwrite",
    "parse_instructions",
    "sampling_progress",
    "writer#save_nifti",
    "writer#save_png",
    "writer#save_gif",
    "writer#save_velocities",
    "evaluation_config#plot",
)
#: config keys whose values are text or paths from the user: MONAI would evaluate a ``$``-prefixed one as Python
LITERAL_KEYS = ("instruction", "instruction_file", "template")
#: what :func:`fit_intensity` does with a template outside the declared intensity range
INTENSITY_MODES = ("normalise", "refuse")
#: slack on the declared intensity range, as a fraction of its width: scanner noise and a bias field overshoot a
#: [0, 1] template by a few per cent (the simulated cohorts reach 0.96), a 0-255 image by a factor of 255
INTENSITY_TOLERANCE = 0.05

_PACKAGE_DIR = Path(__file__).resolve().parents[1]


class BundleInputError(ValueError):
    """An input of a bundle run that cannot be used; the message names the input, the form expected and the fix."""


# --------------------------------------------------------------------------------------------------
# one-line errors on the command line
# --------------------------------------------------------------------------------------------------
def as_bool(value: Any, name: str) -> bool:
    """Read a boolean option strictly: a bool, or the text ``true`` / ``false`` (any case).

    ``python -m monai.bundle run ... --writer#save_png false`` passes the *string* ``"false"``, which Python
    reads as true; anything but the two words is refused rather than guessed.

    Args:
        value: the option's value.
        name: its config key, for the message.

    Returns:
        the boolean.

    Raises:
        BundleInputError: any other value (``"yes"``, ``1``, ``None``, ...).
    """
    if isinstance(value, bool) or type(value).__name__ == "bool_":  # numpy's bool too
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    raise BundleInputError(f"--{name} must be true or false, got {value!r}; pass --{name} true or --{name} false.")


def _raised_in_package(err: BaseException) -> bool:
    tb = err.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    try:
        return Path(tb.tb_frame.f_code.co_filename).resolve().is_relative_to(_PACKAGE_DIR)
    except (OSError, ValueError):
        return False


def _is_input_error(err: BaseException) -> bool:
    """An error that monai_igg raised about an input (not a bug: those keep their traceback)."""
    if isinstance(err, BundleInputError) or type(err).__module__.startswith("monai_igg"):
        return True
    return isinstance(err, (ValueError, OSError)) and _raised_in_package(err)


def one_line_error(err: BaseException) -> str | None:
    """The message to print for an exception chain: its input error, or None when it holds none.

    MONAI wraps an exception raised while a config expression is evaluated in ``RuntimeError("Failed to evaluate
    ConfigExpression")``, sometimes several times; the message that names the input is the innermost one that
    monai_igg raised (a :class:`BundleInputError` anywhere in the chain first).

    Args:
        err: the outermost exception.

    Returns:
        the message on one line, or None.
    """
    chain: list[BaseException] = []
    e: BaseException | None = err
    while e is not None and all(e is not c for c in chain):
        chain.append(e)
        e = e.__cause__ or e.__context__
    found = next((c for c in chain if isinstance(c, BundleInputError)), None)
    if found is None:
        found = next((c for c in reversed(chain) if _is_input_error(c)), None)
    if found is None:
        return None
    return " ".join(str(found).split()) or type(found).__name__


def _running_bundle_cli() -> bool:
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    return getattr(spec, "name", "") in ("monai.bundle.__main__", "monai.bundle")


_previous_hook: list[Any] = []


def _bundle_excepthook(exc_type: type, exc: BaseException, tb: Any) -> None:
    line = one_line_error(exc)
    if line is None:
        (_previous_hook[0] if _previous_hook else sys.__excepthook__)(exc_type, exc, tb)
        return
    sys.stdout.flush()
    print(f"ERROR: {line} (add --debug true for the traceback)", file=sys.stderr, flush=True)
    # raised from the hook, SystemExit sets the exit status; the interpreter still runs atexit and flushes
    raise SystemExit(EXIT_INPUT_ERROR)


def install_error_hook(debug: Any = False, force: bool = False) -> bool:
    """Make an input error of a ``python -m monai.bundle`` run end in one line and exit status 2.

    Installed first in every ``initialize`` (and again with ``debug=@debug`` once :func:`check_config` has seen
    that ``debug`` is a plain boolean), a ``sys.excepthook`` prints the message of :func:`one_line_error`
    (``ERROR: ...`` on stderr) and exits with :data:`EXIT_INPUT_ERROR`; other exceptions (bugs) keep their
    traceback. It acts only on the bundle command line (a workflow built in Python raises as usual) and not with
    ``debug``.

    Args:
        debug: keep the full tracebacks (``--debug true``).
        force: install it outside the bundle command line too.

    Returns:
        whether the hook is installed.

    Raises:
        BundleInputError: ``debug`` is not a boolean (with the hook installed, so that this too is one line).
    """
    if not (force or _running_bundle_cli()):
        return False
    if sys.excepthook is not _bundle_excepthook:
        _previous_hook[:] = [sys.excepthook]
        sys.excepthook = _bundle_excepthook
    if as_bool(debug, "debug"):
        sys.excepthook = _previous_hook[0] if _previous_hook else sys.__excepthook__
        return False
    return True


# --------------------------------------------------------------------------------------------------
# the merged config
# --------------------------------------------------------------------------------------------------
def _active_parser() -> Any:
    """The ``ConfigParser`` evaluating the calling config expression.

    MONAI hands an expression the values it references, never the parser or the raw text; but an override such as
    ``--instruction "$..."`` must be read *before* anything references it, because referencing it runs it. The
    parser is found on the call stack (``ConfigParser.get_parsed_content`` is a frame below every expression).
    """
    from monai.bundle import ConfigParser

    frame = inspect.currentframe()
    try:
        while frame is not None:
            obj = frame.f_locals.get("self")
            if isinstance(obj, ConfigParser):
                return obj
            frame = frame.f_back
    finally:
        del frame
    return None


def _strings(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
    elif isinstance(node, Mapping):
        for v in node.values():
            yield from _strings(v)
    elif isinstance(node, (list, tuple)):
        for v in node:
            yield from _strings(v)


def _references(config: Mapping[str, Any]) -> set[str]:
    from monai.bundle.reference_resolver import ReferenceResolver

    refs: set[str] = set()
    for s in _strings(config):
        if "@" in s:  # MONAI spells the separator "::" or "#"; here it is "#"
            refs.update(r.replace("::", "#") for r in ReferenceResolver.match_refs_pattern(s))
    return refs


def _whole_section_keys(section: str, config: Mapping[str, Any]) -> set[str] | None:
    """Keys of a section that the configs pass whole to a function (``**@simulation``): that function's arguments."""
    if section != "simulation":
        return None
    from monai_igg.data import simulate_brain_cohort, simulate_plant_growth

    fn = {"brain": simulate_brain_cohort, "plant": simulate_plant_growth}.get(config.get("task"))
    if fn is None:
        return None
    return {p for p in inspect.signature(fn).parameters if p not in ("out_dir", "overwrite")}


def _unknown_section_keys(config: Mapping[str, Any]) -> tuple[str, str, list[str]] | None:
    """The first key of a section that nothing reads: ``(section, key, the keys that are read)``."""
    refs = _references(config)
    for section, value in config.items():
        if section.startswith("_") or not isinstance(value, Mapping) or "_target_" in value:
            continue
        if section in refs:  # passed whole: its keys are the arguments of the function it goes to, when known
            known = _whole_section_keys(section, config)
            if known is None:
                continue
        else:
            known = {r.split("#")[1] for r in refs if r.startswith(section + "#")}
            if not known:
                continue  # no config of this run reads the section (another run id's, e.g. training's in inference)
        unknown = [k for k in value if str(k) not in known]
        if unknown:
            return section, str(unknown[0]), sorted(known)
    return None


def check_config(
    literal_keys: Sequence[str] = LITERAL_KEYS, boolean_keys: Sequence[str] = BOOLEAN_KEYS, parser: Any = None
) -> None:
    """Check the merged config (files and overrides) before anything in it is evaluated.

    - a value of ``literal_keys`` that begins with ``$`` is refused: MONAI evaluates such a value as Python the
      moment it is referenced, so ``--instruction "$__import__('os').system(...)"`` would run (text goes in
      ``--instruction_file``, which is read, never evaluated);
    - a key of a section that the run reads key by key (``sampling``, ``writer``, ``evaluation_config``, ...) but
      that no expression reads, or a key of ``simulation`` that the simulator does not take, is refused naming
      the closest known key: ``--sampling#num_sample 1`` would otherwise do nothing;
    - a value of ``boolean_keys`` must be a bool or ``true`` / ``false`` (:func:`as_bool`; an expression is not).

    Args:
        literal_keys: keys that must not hold expressions.
        boolean_keys: keys that must hold booleans.
        parser: the ``ConfigParser`` (default: the one evaluating this call, see :func:`_active_parser`).

    Raises:
        BundleInputError: the first problem found; the message names the key and the fix.
    """
    parser = parser if parser is not None else _active_parser()
    if parser is None:
        logger.debug("check_config: not called from a bundle config, nothing to check.")
        return
    config = parser.get()
    for key in literal_keys:
        raw = parser.get(key)
        if isinstance(raw, str) and raw.startswith("$"):
            fix = ("put the text in a file and pass --instruction_file FILE" if key == "instruction"
                   else "pass the path without the leading '$'")
            raise BundleInputError(
                f"--{key} begins with '$', which MONAI's config parser would run as Python code; refused: {fix}."
            )
    for key in boolean_keys:
        raw = parser.get(key)
        if raw is not None:  # a flag: literal like the text inputs (a "$..." value would run as code)
            as_bool(raw, key)
    unknown = _unknown_section_keys(config)
    if unknown is not None:
        section, key, known = unknown
        close = difflib.get_close_matches(key, known, n=1)
        hint = f"did you mean --{section}#{close[0]}?" if close else f"the keys of {section!r} are {known}."
        raise BundleInputError(f"--{section}#{key} is not a key of {section!r}, nothing would read it; {hint}")


# --------------------------------------------------------------------------------------------------
# files and folders
# --------------------------------------------------------------------------------------------------
def check_output_dir(path: PathLike, name: str = "output_dir", overwrite: Any = None, create: bool = True) -> str:
    """Prove that files can be written into ``path``; keep the outputs of an earlier run unless ``overwrite``.

    Args:
        path: the folder.
        name: the config key, for the message.
        overwrite: None (no check), or whether a folder that already holds files may be written into
            (``--overwrite``; :func:`as_bool`).
        create: leave the folder created; with False the check leaves nothing behind (the run creates it when it
            writes), so that a run refused later leaves no empty folder.

    Returns:
        ``str(path)``.

    Raises:
        PermissionError: the folder cannot be created or written; the message names it.
        BundleInputError: the folder holds files and ``overwrite`` is false, or it is a file.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise BundleInputError(f"{name}='{p}' is a file, not a folder; choose a folder with --{name} DIR.")
    if overwrite is not None and not as_bool(overwrite, "overwrite") and p.is_dir():
        held = sorted(c.name for c in p.iterdir())
        if held:
            shown = ", ".join(held[:3]) + (", ..." if len(held) > 3 else "")
            raise BundleInputError(
                f"{name}='{p}' already holds the outputs of an earlier run ({shown}); pass --overwrite true to "
                f"replace them, or choose another --output_dir."
            )
    missing = []
    q = p
    while not q.exists() and q != q.parent:
        missing.append(q)
        q = q.parent
    try:
        for _ in range(3):  # another process (a distributed rank) may remove a folder it created meanwhile
            try:
                p.mkdir(parents=True, exist_ok=True)
                probe = p / f".write_test_{os.getpid()}_{uuid.uuid4().hex[:8]}"
                probe.write_bytes(b"")
                probe.unlink()
                break
            except FileNotFoundError:
                continue
        else:
            raise FileNotFoundError(f"'{p}' vanished while it was checked")
    except OSError as e:
        raise PermissionError(
            f"no write access to the output directory {name}='{p}' ({type(e).__name__}: {e}); "
            f"choose a writable folder with --{name} DIR."
        ) from e
    finally:
        if not create:
            for d in missing:  # deepest first; a folder another process has filled stays
                try:
                    d.rmdir()
                except OSError:
                    break
    return str(p)


def check_files_exist(*paths: PathLike, hint: str = "") -> list[str]:
    """Raise ``FileNotFoundError`` naming the first missing file (``hint`` says how to make it)."""
    for p in paths:
        if not Path(p).is_file():
            raise FileNotFoundError(f"required file '{p}' does not exist{'; ' + hint if hint else ''}.")
    return [str(p) for p in paths]


def check_datalist(
    datalist: PathLike,
    data_list_keys: Sequence[str] = ("training", "validation", "test"),
    required_keys: Sequence[str] = ("training",),
    task: str | None = None,
) -> str:
    """Validate a datalist before anything runs: every listed split, every entry, every file.

    Args:
        datalist: the JSON file.
        data_list_keys: the splits to check when present.
        required_keys: splits that must be present and non-empty.
        task: ``"brain"`` / ``"plant"`` (None: the file's ``task``).

    Returns:
        ``str(datalist)``.

    Raises:
        FileNotFoundError: the datalist or a file it names is missing (the message names the file and
            the entry).
        ValueError: invalid JSON, a missing required split, an invalid entry.
    """
    from monai_igg.data.datalist import load_longitudinal_datalist

    path = Path(datalist)
    if not path.is_file():
        raise FileNotFoundError(f"datalist '{path}' does not exist; set --datalist to a datalist JSON file.")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"datalist '{path}' is not valid JSON: {e}") from e
    for key in data_list_keys:
        if key not in doc:
            if key in required_keys:
                lists = [k for k, v in doc.items() if isinstance(v, list)]
                raise ValueError(f"datalist '{path}' has no {key!r} list; lists present: {lists}.")
            continue
        entries = load_longitudinal_datalist(path, data_list_key=key, task=task, check_files=True)
        if key in required_keys and not entries:
            raise ValueError(f"datalist '{path}': the {key!r} list is empty.")
    return str(path)


# --------------------------------------------------------------------------------------------------
# inference inputs
# --------------------------------------------------------------------------------------------------
def fit_intensity(image: Any, value_range: Sequence[float], mode: str = "normalise", name: str = "template") -> tuple:
    """Bring a template into the intensity range the model was trained on, or refuse it.

    A template within ``value_range`` (plus :data:`INTENSITY_TOLERANCE` of its width) is returned as it is; one
    outside (e.g. a 0-255 image for a [0, 1] model) is rescaled min-max onto ``value_range`` (``"normalise"``) or
    refused (``"refuse"``).

    Args:
        image: the template (tensor or MetaTensor; the metadata is kept).
        value_range: ``(lo, hi)`` of ``inference_data_format``.
        mode: one of :data:`INTENSITY_MODES` (``"normalize"`` is accepted too).
        name: the template's path, for the message.

    Returns:
        ``(image, original)``: the image to use, and its original ``(min, max)`` when it was rescaled (else None).

    Raises:
        BundleInputError: ``mode`` is unknown; the template is outside the range and ``mode`` is ``"refuse"``; or
            it is constant (nothing to rescale).
    """
    mode = str(mode).lower().replace("normalize", "normalise")
    if mode not in INTENSITY_MODES:
        raise BundleInputError(f"--intensity must be one of {list(INTENSITY_MODES)}, got {mode!r}.")
    lo, hi = float(value_range[0]), float(value_range[1])
    vmin, vmax = float(image.min()), float(image.max())
    tol = INTENSITY_TOLERANCE * (hi - lo)
    if vmin >= lo - tol and vmax <= hi + tol:
        return image, None
    where = f"template '{name}' has intensities in [{vmin:g}, {vmax:g}], the model takes [{lo:g}, {hi:g}]"
    if mode == "refuse":
        raise BundleInputError(
            f"{where} (inference_data_format); rescale it to [{lo:g}, {hi:g}], or pass --intensity normalise to "
            f"rescale it min-max here."
        )
    if not vmax > vmin:
        raise BundleInputError(f"{where} and is constant: there is no anatomy to deform; give another template.")
    return (image - vmin) / (vmax - vmin) * (hi - lo) + lo, (vmin, vmax)


def _shape_text(shape: Sequence[int]) -> str:
    return "x".join(str(int(s)) for s in shape)


def check_inference_inputs(
    items: Sequence[Mapping[str, Any]],
    image_shape: Sequence[int],
    in_channels: int,
    task: str = "brain",
    covariates: Sequence[Any] | None = None,
    value_range: Sequence[float] | None = (0.0, 1.0),
    intensity: str = "normalise",
    native: Any = False,
) -> int:
    """Check every inference input before a model is loaded: the template's size, channels and intensities, and
    the covariates.

    Args:
        items: the entries of :func:`monai_igg.engines.inference.inference_items` (``source``, ``covariates``).
        image_shape: the model's grid (``image_shape``).
        in_channels: the model's image channels.
        task: ``"brain"`` or ``"plant"`` (how a template file is read).
        covariates: the model's covariate specs (None: the task's).
        value_range: the intensity range of ``inference_data_format`` (None: not checked).
        intensity: what to do outside it, see :func:`fit_intensity` (a rescale is logged here).
        native: the templates are raw scans that the run preprocesses itself (the 3D bundle's ``native_template``):
            their grid and intensities are not checked here.

    Returns:
        the number of inputs.

    Raises:
        BundleInputError: a template of another size or channel count, intensities outside ``value_range`` with
            ``intensity="refuse"``, an unreadable template, or a covariate that is not a valid value.
    """
    import torch

    from monai_igg.engines.inference import _load_template
    from monai_igg.networks.covariates import covariate_specs, covariates_to_tensor

    expected = (int(in_channels), *(int(s) for s in image_shape))
    form = f"{expected[0]}-channel {_shape_text(expected[1:])} images"
    for item in items:
        if native:
            break
        path = str(item["source"])
        try:
            img = _load_template(path, task)
        except Exception as e:  # the reader's own error names the format, this line names the input
            raise BundleInputError(
                f"template '{path}' cannot be read ({type(e).__name__}: {' '.join(str(e).split())[:200]}); the model "
                f"takes {form} (NIfTI{', or an RGB label PNG' if task == 'plant' else ''})."
            ) from e
        if tuple(img.shape) != expected:
            got = f"{img.shape[0]}-channel {_shape_text(img.shape[1:])}" if img.ndim > 1 else _shape_text(img.shape)
            raise BundleInputError(
                f"template '{path}' is a {got} image, the model takes {form} (image_size={expected[1]}); resample "
                f"it to {_shape_text(expected[1:])} (e.g. monai.transforms.Resize) or use a bundle trained for its "
                f"size."
            )
        bad = int((~torch.isfinite(img)).sum())
        if bad:
            raise BundleInputError(
                f"template '{path}' has {bad} non-finite voxel(s) (NaN or Inf); give a finite image "
                f"(monai_igg.transforms.EnsureFinite repairs one)."
            )
        if value_range is not None:
            _, original = fit_intensity(img, value_range, intensity, name=path)
            if original is not None:
                logger.warning(
                    f"template '{path}': intensities [{original[0]:g}, {original[1]:g}] lie outside "
                    f"[{float(value_range[0]):g}, {float(value_range[1]):g}] of inference_data_format; rescaled "
                    f"min-max onto it (--intensity refuse stops instead)."
                )
    specs = covariate_specs(task) if covariates is None else covariates
    for item in items:
        try:
            covariates_to_tensor(specs, dict(item.get("covariates") or {}), 1)
        except ValueError as e:
            raise BundleInputError(
                f"inference input '{item['source']}': {' '.join(str(e).split()).rstrip('.')}; give it with --age, "
                f"--sex, --diagnosis, --interval_years or --interval_hours (e.g. --age 72 --sex F)."
            ) from e
    return len(items)


def check_checkpoint_config(path: PathLike, network: Any, name: str = "network_def") -> str:
    """Check that the ``config`` stored in a weights file equals the ``config`` of the network built to load it.

    The bundles build their networks from config values (``network_def``, ``autoencoder_def``) and load the
    weights with MONAI's ``CheckpointLoader``; a file trained with other values (e.g. with ``quick.json``)
    would fail there with a list of tensor shapes. This check names the values that differ instead.

    Args:
        path: a file written by :func:`monai_igg.engines.bundle.export_autoencoder` /
            :func:`~monai_igg.engines.bundle.export_diffusion` (``{"config", "network"}``).
        network: the network built from the bundle config (it has a ``config`` dict).
        name: the config key of ``network``, for the message.

    Returns:
        ``str(path)``.

    Raises:
        ValueError: the file has no ``config`` entry, or its values differ from the network's (the message
            names the file and every differing key with both values).
    """
    from monai_igg.engines.checkpoint import load_checkpoint_file

    state = load_checkpoint_file(path, map_location="cpu", kind=f"{name} weights")
    saved = state.get("config")
    if not isinstance(saved, Mapping):
        raise ValueError(f"'{path}' has no 'config' entry: it was not written by the bundle's training.")
    built = dict(network.config)
    # a key the file lacks was added to the network after the file was written: the file was trained with that
    # argument's default, so the config agrees when it builds the default
    defaults = {k: p.default for k, p in inspect.signature(type(network).__init__).parameters.items()
                if p.default is not inspect.Parameter.empty}
    saved = {**{k: defaults[k] for k in built if k not in saved and k in defaults}, **saved}
    keys = sorted(set(saved) | set(built))
    diff = [f"{k}: file {saved.get(k)!r}, config {built.get(k)!r}" for k in keys if saved.get(k) != built.get(k)]
    if diff:
        raise ValueError(
            f"the weights in '{path}' were trained with other {name} values than the config builds ("
            + "; ".join(diff)
            + "). Run with the config files they were trained with (for the shipped weights: add quick.json), "
            "or point --ckpt_dir at weights trained with this config."
        )
    return str(path)

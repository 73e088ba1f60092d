"""Bad inputs on the bundles' command line: each ends in one line naming the input, exit status 2, nothing left behind.

Every probe is one row of :data:`PROBES`: ``(id, bundle, arguments, exit status, regex)``, plus the files that must
not exist afterwards (``{tmp}`` and the other ``{...}`` fields are filled in from the fixtures). The regex is searched
in the run's stderr and stdout together. A run refused with status 2 must also end in one ``ERROR:`` line on stderr
with no traceback, and must not have created its inference folder.

A ``python -m monai.bundle`` process spends most of its time importing MONAI (15 s and more on a loaded 2-core
machine); the probes run in processes forked from one that has imported it once, each started the way the
interpreter starts ``-m monai.bundle`` (``runpy``, then ``sys.excepthook`` for an uncaught exception), and one probe
also runs in a real ``python -m monai.bundle`` process.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
BUNDLES_DIR = ROOT / "bundles"

PAYLOAD = "$__import__('os').system('touch {marker}') or 'a'"
# the cheapest configuration that still samples: no text encoder to load, one sample of two steps, no figures
FAST = ["--text_encoder_name", "none", "--sampling#num_samples", "1", "--sampling#num_inference_steps", "2",
        "--sampling#confidence_samples", "0", "--writer#save_gif", "false"]

# (id, bundle, arguments, exit status, regex, paths that must not exist); run id "inference" unless the arguments
# start with another
PROBES = [
    ("template-of-another-size", "igg_brain_mri", ["--template", "{small}"], 2,
     r"ERROR: template '.*small\.nii\.gz' is a 1-channel 32x48 image, the model takes 1-channel 64x64 images", ()),
    ("intensities-refused", "igg_brain_mri", ["--template", "{t255}", "--intensity", "refuse"], 2,
     r"intensities in \[0, 2[\d.]+\], the model takes \[0, 1\].*--intensity normalise", ()),
    ("intensities-normalised", "igg_brain_mri", ["--template", "{t255}", *FAST], 0,
     r"intensities \[0, 2[\d.]+\] lie outside \[0, 1\] of inference_data_format; rescaled min-max", ()),
    ("code-in-instruction-2d", "igg_brain_mri", ["--template", "{t64}", "--instruction", PAYLOAD], 2,
     r"--instruction begins with '\$'.*--instruction_file", ("{marker}",)),
    ("code-in-instruction-3d", "igg_brain_mri_3d", ["--instruction", PAYLOAD], 2,
     r"--instruction begins with '\$'", ("{marker}",)),
    ("code-in-instruction-plant", "igg_plant", ["--instruction", PAYLOAD], 2,
     r"--instruction begins with '\$'", ("{marker}",)),
    ("misspelt-section-key", "igg_brain_mri", ["--template", "{t64}", "--sampling#num_sample", "1"], 2,
     r"--sampling#num_sample is not a key of 'sampling'.*did you mean --sampling#num_samples\?", ()),
    ("misspelt-evaluate-key", "igg_brain_mri", ["evaluate", "--evaluation_config#num_sample", "2"], 2,
     r"did you mean --evaluation_config#num_samples\?", ()),
    ("boolean-not-true-or-false", "igg_brain_mri", ["--template", "{t64}", "--writer#save_png", "yes"], 2,
     r"--writer#save_png must be true or false, got 'yes'", ()),
    ("boolean-false-is-false", "igg_brain_mri", ["--template", "{t64}", *FAST, "--writer#save_png", "false"], 0,
     r"IGG inference: 1 sequences of 1 templates written", ("{out}/inference/*/*.png",)),
    ("earlier-outputs-kept", "igg_brain_mri", ["--template", "{t64}", "--inference_dir", "{earlier}/inference"], 2,
     r"inference_dir='.*earlier/inference' already holds the outputs of an earlier run.*--overwrite true", ()),
    ("covariate-not-a-number", "igg_brain_mri", ["--template", "{t64}", "--age", "abc"], 2,
     r"covariate 'age': 'abc' is not a number.*--age 72", ()),
    ("weights-missing", "igg_brain_mri", ["--template", "{t64}", "--ckpt_dir", "{tmp}/nowhere"], 2,
     r"required file '.*nowhere/model_autoencoder\.pt' does not exist", ()),
    ("weights-pickle-refused", "igg_brain_mri", ["--template", "{t64}", "--ckpt_dir", "{evil}"], 2,
     r"refused by the safe loader", ("{pickle_marker}",)),
    ("datalist-malformed", "igg_brain_mri", ["--datalist", "{bad_datalist}"], 2, r"is not valid JSON", ()),
    ("debug-keeps-the-traceback", "igg_brain_mri", ["--template", "{small}", "--debug", "true"], 1,
     r"Traceback \(most recent call last\)(.|\n)*BundleInputError: template '.*small\.nii\.gz' is a 1-channel", ()),
]

# The process the probes are forked from: it imports what every bundle run imports, then runs one request per line
# of stdin ({"argv", "cwd", "stdout", "stderr"}) in a child and answers its exit status.
_SERVER = textwrap.dedent(
    """
    import json, os, runpy, sys
    import torch, monai.bundle.scripts, monai_igg.engines.bundle, monai_igg.engines.generate  # noqa: F401

    def exit_code(code):
        if code is None:
            return 0
        if isinstance(code, int):
            return code
        print(code, file=sys.stderr)
        return 1

    def child(req):
        os.chdir(req["cwd"])
        for fd, name in ((1, "stdout"), (2, "stderr")):
            f = os.open(req[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, fd)
            os.close(f)
        sys.argv = list(req["argv"])  # argv[0] becomes the module's file, as with -m
        try:  # what the interpreter does with `python -m monai.bundle ...`
            runpy.run_module("monai.bundle", run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as e:
            code = exit_code(e.code)
        except BaseException as e:
            try:
                sys.excepthook(type(e), e, e.__traceback__)
                code = 1
            except SystemExit as s:
                code = exit_code(s.code)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

    print("ready", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            child(req)
        _, status = os.waitpid(pid, 0)
        print(json.dumps({"rc": os.waitstatus_to_exitcode(status)}), flush=True)
    """
)


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1",
            "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)}


def _argv(bundle: str, args: list[str], out: Path) -> list[str]:
    run_id = "inference"
    if args and not args[0].startswith("--"):
        run_id, args = args[0], args[1:]
    names = {"inference": ["inference.json", "quick.json"],
             "evaluate": ["inference.json", "evaluate.json", "quick.json"]}
    configs = [str(BUNDLES_DIR / bundle / "configs" / n) for n in names[run_id]]
    return ["monai.bundle", "run", run_id, "--config_file", json.dumps(configs), "--bundle_root",
            str(BUNDLES_DIR / bundle), "--output_dir", str(out), "--num_threads", "1", *args]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """The files the probes name: templates, weights, a datalist, a folder with earlier outputs."""
    import nibabel as nib

    from monai_igg.data.template import load_template

    tmp = tmp_path_factory.mktemp("bad_inputs")
    slice64 = load_template(2, 64, keys=("image",))["image"][0].numpy().astype(np.float32)
    files = {"tmp": str(tmp), "marker": str(tmp / "payload_ran"), "pickle_marker": str(tmp / "pickle_ran")}
    for name, arr in (("t64", slice64), ("t255", slice64 * 255.0), ("small", np.random.rand(32, 48))):
        files[name] = str(tmp / f"{name}.nii.gz")
        nib.save(nib.Nifti1Image(arr.astype(np.float32), np.eye(4)), files[name])
    evil = tmp / "evil"
    evil.mkdir()

    class Payload:  # what an untrusted .pt can hold: unpickling it would run a command
        def __reduce__(self):
            return (os.system, (f"touch {files['pickle_marker']}",))

    torch.save({"config": {}, "network": Payload()}, evil / "model_autoencoder.pt")
    torch.save({"config": {}, "network": {}}, evil / "model.pt")
    files["evil"] = str(evil)
    files["bad_datalist"] = str(tmp / "bad_datalist.json")
    Path(files["bad_datalist"]).write_text('{"test": [{"source": "a.nii.gz",')
    earlier = tmp / "earlier" / "inference"
    (earlier / "000_template").mkdir(parents=True)
    (earlier / "summary.json").write_text(json.dumps({"num_templates": 1, "items": [{"name": "000_template"}]}))
    files["earlier"] = str(tmp / "earlier")
    return files


@pytest.fixture(scope="module")
def server():
    proc = subprocess.Popen([sys.executable, "-c", _SERVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True, env=_env(), cwd=str(ROOT))
    assert proc.stdout.readline().strip() == "ready"

    def run(argv: list[str], stdout: Path, stderr: Path) -> int:
        proc.stdin.write(json.dumps({"argv": argv, "cwd": str(ROOT), "stdout": str(stdout), "stderr": str(stderr)})
                         + "\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())["rc"]

    yield run
    proc.stdin.close()
    proc.wait(timeout=60)


def _fill(text: str, fields: dict) -> str:
    return text.format(**fields)


def _check(probe: tuple, rc: int, out: str, err: str, fields: dict) -> None:
    pid, _, _, want_rc, regex, absent = probe
    assert rc == want_rc, f"{pid}: exit status {rc}, expected {want_rc}\n{err[-3000:]}"
    assert re.search(regex, err + out), f"{pid}: no match for {regex!r} in\n{err[-3000:]}\n{out[-2000:]}"
    if want_rc == 2:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert lines and lines[-1].startswith("ERROR: "), f"{pid}: does not end in one ERROR line:\n{err[-2000:]}"
        assert "Traceback" not in err, f"{pid}: a traceback was printed:\n{err[-3000:]}"
        assert not (Path(fields["out"]) / "inference").exists(), f"{pid}: left an inference folder behind"
    for pattern in absent:
        found = list(Path("/").glob(_fill(pattern, fields).lstrip("/")))
        assert not found, f"{pid}: {found} exist"


@pytest.mark.parametrize("probe", PROBES, ids=[p[0] for p in PROBES])
def test_bad_input(probe, inputs, server, tmp_path):
    pid, bundle, args, *_ = probe
    fields = {**inputs, "out": str(tmp_path / "out")}
    argv = _argv(bundle, [_fill(a, fields) for a in args], tmp_path / "out")
    rc = server(argv, tmp_path / "stdout.txt", tmp_path / "stderr.txt")
    _check(probe, rc, (tmp_path / "stdout.txt").read_text(), (tmp_path / "stderr.txt").read_text(), fields)


def test_one_probe_in_a_real_bundle_process(inputs, tmp_path):
    """The first probe in ``python -m monai.bundle`` itself: the interpreter's own top level prints the one line."""
    probe = PROBES[0]
    fields = {**inputs, "out": str(tmp_path / "out")}
    argv = _argv(probe[1], [_fill(a, fields) for a in probe[2]], tmp_path / "out")
    proc = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, env=_env(), cwd=str(ROOT),
                          timeout=300)
    _check(probe, proc.returncode, proc.stdout, proc.stderr, fields)

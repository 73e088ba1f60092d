"""The README's main job, exactly as the README writes it, from a fresh working directory.

The commands are parsed from README.md, not retyped. Two things differ from a user's run, and only
these: (1) every ``--config_file`` list gets one more overlay (the tiny sizes of ``test_bundles.py``)
so that the job takes seconds; (2) the leading ``bash tools/setup.sh`` step is not re-run, because the
test suite already runs inside the environment it built, and re-running it from a copy would re-point
the editable install. The working directory is a new temporary folder holding only links to the
repository's ``bundles/`` and ``.venv`` (what the README's relative paths name), so a relative
``--output_dir`` is resolved there, as for a user who cloned the repository.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from test_bundles import _tiny  # the tiny overlay shared with the bundle tests

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SETUP = "bash tools/setup.sh"


def readme_main_job() -> str:
    """The first command of the README's quick-start block (the main job)."""
    text = README.read_text()
    block = re.search(r"## Quick start.*?```bash\n(.*?)```", text, flags=re.S)
    assert block, "README.md has no '## Quick start' bash block"
    commands = [ln for ln in block.group(1).splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert len(commands) >= 2, f"the quick-start block must hold the main job and the test command, got {commands}"
    return commands[0]


def _with_overlay(command: str, overlay: Path) -> str:
    """Append ``overlay`` to every ``--config_file "[...]"`` list of ``command``."""
    pattern = re.compile(r"""--config_file "\[(.*?)\]\"""")
    found = pattern.findall(command)
    assert found, f"no --config_file list in the README main job: {command}"
    return pattern.sub(lambda m: f'--config_file "[{m.group(1)},\'{overlay}\']"', command)


def test_readme_main_job_parses():
    cmd = readme_main_job()
    assert cmd.startswith(SETUP + " && "), f"the main job must start with the set-up step: {cmd}"
    assert "--output_dir outputs/" in cmd, "the README main job must write under a relative outputs/ folder"
    for run_id in ("training", "inference", "evaluate"):
        assert f"run {run_id} " in cmd, f"the README main job does not run {run_id!r}"
    # every bundle config file it names exists
    for name in re.findall(r"\$B/([\w.]+\.json)", cmd):
        assert (ROOT / "bundles" / "igg_brain_mri" / "configs" / name).is_file(), name


@pytest.mark.slow
def test_readme_main_job_runs_from_a_fresh_directory(tmp_path):
    work = tmp_path / "fresh clone"  # a space in the path, as users have
    work.mkdir()
    (work / "bundles").symlink_to(ROOT / "bundles")
    (work / ".venv").symlink_to(Path(sys.prefix))
    overlay = tmp_path / "tiny.json"
    overlay.write_text(json.dumps(dict(_tiny("igg_brain_mri"), text_encoder_name="minilm")))
    cmd = _with_overlay(readme_main_job()[len(SETUP + " && ") :], overlay)
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run(["bash", "-c", cmd], cwd=work, env=env, capture_output=True, text=True, timeout=900)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"README main job failed (rc {proc.returncode}):\n{log[-6000:]}"
    out_arg = shlex.split(cmd)[shlex.split(cmd).index("--output_dir") + 1]
    out = work / out_arg
    # the datalist the simulator wrote resolves from its own folder, with relative entries
    datalists = list((out / "data").glob("*/datalist.json"))
    assert len(datalists) == 1, datalists
    doc = json.loads(datalists[0].read_text())
    assert not Path(doc["training"][0]["source"]).is_absolute()
    assert (datalists[0].parent / doc["training"][0]["source"]).is_file()
    for rel in ("models/model_autoencoder.pt", "models/model.pt", "inference/summary.json",
                "evaluation/report.md", "evaluation/report.json", "evaluation/dose_response.png"):
        assert (out / rel).is_file(), f"the main job did not write {rel}"
    # it ends by saying what it learned and where the report is
    assert "IGG main-job summary" in log
    assert str(Path(out_arg) / "evaluation" / "report.md") in log or str(out / "evaluation" / "report.md") in log

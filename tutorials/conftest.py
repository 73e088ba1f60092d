"""pytest runs the notebooks of this folder through nbmake with their quick parameters.

nbmake comes with the ``tutorials`` extra. Where it is installed, this file turns it on (``--nbmake``, with a cell
timeout of :data:`NBMAKE_TIMEOUT` seconds unless ``--nbmake-timeout`` is given), so that ``python -m pytest`` runs
the tests and the tutorials. Without it (or with ``-p no:nbmake``) every notebook is still collected, as one item that
is skipped with the reason, and pytest's own options do not depend on the plugin.

The kernels are subprocesses of pytest and inherit its environment: ``IGG_TUTORIAL_QUICK=1`` makes every notebook's
parameters cell choose the small sizes and epochs, and one intra-op thread per kernel is faster for these tiny
tensors (and fairer to the other tests) than several.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ["IGG_TUTORIAL_QUICK"] = "1"
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

#: cell timeout (seconds) of the executed tutorials
NBMAKE_TIMEOUT = 600
SKIP_REASON = (
    "the tutorials are executed by nbmake, which is not installed or not enabled here "
    "(pip install -e '.[tutorials]')"
)


def _nbmake_enabled(config: pytest.Config) -> bool:
    return config.pluginmanager.hasplugin("nbmake")


def _is_notebook(file_path: Path) -> bool:
    # the files nbmake collects
    return file_path.suffix == ".ipynb" and "_build" not in file_path.parts


def pytest_configure(config: pytest.Config) -> None:
    """Turn nbmake on where it is installed, with the tutorials' cell timeout.

    Args:
        config: the pytest configuration.
    """
    if not _nbmake_enabled(config):
        return
    config.option.nbmake = True
    given = any(str(a).startswith("--nbmake-timeout") for a in config.invocation_params.args)
    if not given:
        config.option.nbmake_timeout = NBMAKE_TIMEOUT


class _SkippedNotebook(pytest.Item):
    """A notebook that cannot run here: skipped with :data:`SKIP_REASON`."""

    def runtest(self) -> None:
        pytest.skip(SKIP_REASON)

    def reportinfo(self):
        return self.path, 0, self.name


class _NotebookWithoutNbmake(pytest.File):
    """A notebook collected without nbmake: one item, named as nbmake names it."""

    def collect(self):
        yield _SkippedNotebook.from_parent(self, name=self.path.name)


def pytest_collect_file(file_path: Path, parent: pytest.Collector):
    """Collect each notebook as a skipped item when nbmake does not collect it.

    Args:
        file_path: a file of this folder.
        parent: its collector.

    Returns:
        a collector of the notebook, or None (nbmake collects it, or it is not a notebook).
    """
    if _is_notebook(file_path) and not _nbmake_enabled(parent.config):
        return _NotebookWithoutNbmake.from_parent(parent, path=file_path)
    return None

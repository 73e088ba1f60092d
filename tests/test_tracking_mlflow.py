"""``--tracking mlflow`` tracks both training stages of a bundle, here into a local SQLite store.

MONAI's ``MLFlowHandler`` (and MLflow >= 3.13) refuse the old ``file:`` store; a local store is an SQLite file
(``sqlite:///<path>/mlruns.db``, MONAI's default), which needs the ``tracking`` extra.
"""

import pytest
import torch

pytest.importorskip("mlflow")
pytest.importorskip("sqlalchemy")
pytest.importorskip("alembic")

from monai.handlers import MLFlowHandler  # noqa: E402
from monai.utils import path_to_sqlite_uri  # noqa: E402
from test_bundles import _configs, _overlay, _tiny, _workflow  # noqa: E402

from monai_igg.engines.bundle import FollowTracking  # noqa: E402


def test_both_stages_log_to_a_local_store(tmp_path):
    import mlflow

    bundle = "igg_brain_mri"
    files = _configs(bundle, "train.json") + [_overlay(tmp_path / "tiny.json", _tiny(bundle))]
    uri = path_to_sqlite_uri(str(tmp_path / "mlruns.db"))
    wf = _workflow(bundle, files, run_id="training", tracking="mlflow", output_dir=str(tmp_path / "out"),
                   simulation_dir=str(tmp_path / "data"), tracking_uri=uri, experiment_name="igg_test")
    stage1 = wf.parser.get_parsed_content("train#trainer")
    assert any(isinstance(h, MLFlowHandler) for h in wf.parser.get_parsed_content("train#handlers"))
    wf.run()
    stage2 = wf.parser.get_parsed_content("diffusion#trainer")  # the one that ran (parsed content is cached)
    client = mlflow.MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("igg_test")
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 2
    by_name = {r.info.run_name: r for r in runs}
    assert "diffusion" in by_name
    for run in runs:
        assert run.info.status == "FINISHED"
        history = client.get_metric_history(run.info.run_id, "train_loss")
        assert history and all(torch.isfinite(torch.tensor(m.value)) for m in history)
    # every iteration of each stage was logged, with the stage's own loss
    steps = {name: len(client.get_metric_history(r.info.run_id, "train_loss")) for name, r in by_name.items()}
    assert steps["diffusion"] == stage2.state.iteration
    (stage1_name,) = set(by_name) - {"diffusion"}
    assert steps[stage1_name] == stage1.state.iteration
    stage2_loss = client.get_metric_history(by_name["diffusion"].info.run_id, "train_loss")[-1].value
    assert stage2_loss == pytest.approx(float(stage2.state.output[0]["loss"]), rel=1e-5)


def test_follow_tracking_without_tracking_attaches_nothing():
    from ignite.engine import Engine

    follow = FollowTracking([object()], run_name="diffusion")
    assert follow.handlers == []
    engine = Engine(lambda e, b: None)
    follow.attach(engine)  # no MLflow handler: the engine keeps only its own handlers
    assert not any(engine._event_handlers.values())

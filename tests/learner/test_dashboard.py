"""wandb dashboards: an offline training run read back from its .wandb file, resume,
fail-fast online mode, ``rfp eval --wandb``."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.config import WandbConfig, load_config, to_dict
from common.data import build_dataset
from common.models.registry import build_backbone
from common.viz import keypoint_distribution
from learner import train
from learner.cli import main as cli_main
from learner.dashboard import (
    Dashboard,
    WandbLoginError,
    finish,
    load_api_key,
    resolve_mode,
)
from learner.dashboard_media import SCENE_COLUMNS
from tests.helpers.configs import FAST
from tests.helpers.wandb_file import read_wandb_file, wandb_history


@pytest.fixture
def no_credentials(tmp_path, monkeypatch):
    """No API key anywhere wandb looks: environment, netrc, wandb settings."""
    for var in ("WANDB_API_KEY", "WANDB_IDENTITY_TOKEN_FILE", "WANDB_MODE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb-config"))


def _config(tmp_path: Path, *extra: str, name: str = "run"):
    return load_config(None, [*FAST, f"run_dir={tmp_path / name}", *extra])


def _lines(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _offline_runs(run_dir: Path) -> list[Path]:
    return sorted((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))


def _by_step(rows: list[dict]) -> dict[int, dict]:
    out: dict[int, dict] = {}
    for r in rows:
        out.setdefault(int(r["_step"]), {}).update(r)
    return out


@pytest.mark.slow
def test_offline_training_run_reads_back(tmp_path, no_credentials):
    cfg = _config(
        tmp_path,
        "train.iterations=2",
        "train.val_every=2",
        "wandb.image_every=2",
        "wandb.mode=offline",
    )
    run_dir = train.main(cfg)
    (wandb_file,) = _offline_runs(run_dir)
    run_id, config, rows = wandb_history(wandb_file)
    assert run_id == (run_dir / "wandb_id.txt").read_text().strip()
    # The full configuration, every section.
    for section, values in to_dict(cfg).items():
        assert config[section] == values, section
    steps = _by_step(rows)
    assert sorted(steps) == [0, 1, 2]
    # Every scalar of metrics.jsonl is in wandb with the same value at its step.
    lines = _lines(run_dir)
    for line in lines:
        for key, value in line.items():
            if key != "step":
                assert steps[line["step"]][key] == pytest.approx(value), key
    train_keys = {k for k in lines[0] if k != "step"}
    for key in (
        "train/loss_mean",
        "train/err_q50",
        "train/failure_rate",
        "train/matches",
        "rollout/gt_inlier_ratio",
        "learner/grad_norm_features",
        "learner/lr_features",
        "learner/policy_version",
        "rollout/staleness_max",
        "system/wait_time",
        "system/runs_per_s",
        "system/learner_peak_rss_mb",
    ):
        assert key in train_keys, key
    assert "eval/auc@10" in steps[2]

    # Pictures: the wandb image of step 2 is the PNG in RUN_DIR/images/.
    files = wandb_file.parent / "files"
    for name in ("matches", "heatmap", "heatmap_change"):
        for step in (0, 2):
            media = steps[step][f"eval/pair_{name}"]
            assert media["_type"] == "image-file"
            logged = cv2.imread(str(files / media["path"]))
            png = cv2.imread(str(run_dir / "images" / f"step_{step:06d}_{name}.png"))
            assert logged is not None and np.array_equal(logged, png)
    assert (run_dir / "images" / "step_000002_train_errors.png").is_file()
    for name in ("cumulative_errors", "errors"):
        assert steps[2][f"eval/{name}"]["_type"] == "image-file"
        assert (run_dir / "images" / f"eval_step_000002_{name}.png").is_file()

    # The histogram holds every run of steps 1 and 2 (9 runs per pair and step).
    hist = steps[2]["train/err_hist"]
    assert hist["_type"] == "histogram"
    runs = sum(x["rollout/runs"] for x in lines if "rollout/runs" in x)
    assert sum(hist["values"]) == runs == 18
    assert hist["bins"] == pytest.approx(np.linspace(0.0, 180.0, 37))  # 5-degree bins

    # The per-scene table: one synthetic scene with both validation pairs and the
    # scalars of the eval/ line.
    table = steps[2]["eval/scenes"]
    assert table["_type"] == "table-file"
    content = json.loads((files / table["path"]).read_text())
    assert content["columns"] == SCENE_COLUMNS
    (row,) = content["data"]
    ev = next(x for x in lines if "eval/auc@10" in x)
    got = dict(zip(SCENE_COLUMNS, row, strict=True))
    assert got["scene"] == "synthetic" and got["pairs"] == ev["eval/pairs"] == 2
    assert got["auc@10"] == pytest.approx(ev["eval/auc@10"])
    assert got["matches"] == pytest.approx(ev["eval/matches"])
    assert "eval/auc_curve_table" in steps[2]

    # The heat-map baseline is the distribution of the initial network: the same
    # seed rebuilds it.
    z = np.load(run_dir / "images" / "heatmap_step0.npz")
    torch.manual_seed(cfg.train.seed)
    model, _ = build_backbone(cfg.model)
    pair = build_dataset(cfg.data, "val")[0]
    expected = keypoint_distribution(model.eval(), pair.image0)
    assert int(z["step"]) == 0
    np.testing.assert_allclose(z["heat0"], expected, rtol=1e-6, atol=1e-12)
    assert z["heat0"].sum() == pytest.approx(1.0)


@pytest.mark.slow
def test_resume_logs_to_the_same_run(tmp_path, no_credentials):
    cfg = _config(tmp_path, "train.iterations=2", "wandb.mode=offline")
    run_dir = train.main(cfg)
    cfg = load_config(run_dir / "config.yaml", ["train.iterations=3"])
    train.main(cfg, resume=True)
    run_id = (run_dir / "wandb_id.txt").read_text().strip()
    first, second = _offline_runs(run_dir)  # one per job, both of the same run
    a, b = wandb_history(first), wandb_history(second)
    assert a[0] == b[0] == run_id
    assert sorted(_by_step(a[2])) == [0, 1, 2]
    # The resumed job logs only what came after the checkpoint (no step-0 pictures).
    assert sorted(_by_step(b[2])) == [3]
    assert b[1]["train"]["iterations"] == 3


def test_online_without_api_key_fails_fast(tmp_path, no_credentials, capsys):
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as e:
        cli_main(
            ["train", "--wandb", "online", "--run-dir", str(tmp_path / "r")]
            + [a for kv in FAST for a in ("--set", kv)]
        )
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "wandb.mode=online: no W&B API key is configured" in err
    assert "--wandb offline" in err
    assert time.perf_counter() - t0 < 10.0
    assert not (tmp_path / "r" / "wandb").exists()


def test_online_with_invalid_api_key_fails_fast(tmp_path, no_credentials, monkeypatch):
    cfg = _config(tmp_path, "wandb.mode=online")
    monkeypatch.setenv("WANDB_API_KEY", "not-a-key")
    t0 = time.perf_counter()
    with pytest.raises(WandbLoginError, match="API key is invalid.*40"):
        Dashboard(cfg, tmp_path / "a")
    assert time.perf_counter() - t0 < 2.0
    # Well formed, but the server never answers (a socket on loopback that accepts
    # and stays silent, so no traffic leaves this machine): the check gives up
    # after WANDB_HTTP_TIMEOUT seconds instead of wandb's minute-long init.
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        monkeypatch.setenv(
            "WANDB_BASE_URL", f"http://127.0.0.1:{silent.getsockname()[1]}"
        )
        monkeypatch.setenv("WANDB_API_KEY", "0123456789abcdef" * 3)
        monkeypatch.setenv("WANDB_HTTP_TIMEOUT", "2")
        t0 = time.perf_counter()
        with pytest.raises(WandbLoginError, match="could not be verified|did not"):
            Dashboard(cfg, tmp_path / "b")
        assert time.perf_counter() - t0 < 10.0
    assert resolve_mode("offline") == "offline"  # never asks the server
    with pytest.raises(ValueError, match="wandb.mode: unknown mode 'onlin'"):
        resolve_mode("onlin")


def test_api_key_file_is_read_by_the_driver_only_when_needed(
    tmp_path, no_credentials, monkeypatch
):
    key = tmp_path / "wandb_api_key"
    key.write_text("k" * 40 + "\n")
    # Empty counts as unset; monkeypatch then removes what load_api_key sets.
    monkeypatch.setenv("WANDB_API_KEY", "")
    load_api_key(WandbConfig(api_key_file=str(key)))
    assert os.environ["WANDB_API_KEY"] == "k" * 40
    # A key already in the environment wins over the file.
    monkeypatch.setenv("WANDB_API_KEY", "e" * 40)
    load_api_key(WandbConfig(api_key_file=str(key)))
    assert os.environ["WANDB_API_KEY"] == "e" * 40
    monkeypatch.delenv("WANDB_API_KEY")
    with pytest.raises(WandbLoginError, match="wandb.api_key_file: cannot read .*nope"):
        load_api_key(WandbConfig(api_key_file=str(tmp_path / "nope")))
    (tmp_path / "empty").write_text(" \n")
    with pytest.raises(WandbLoginError, match="empty"):
        load_api_key(WandbConfig(api_key_file=str(tmp_path / "empty")))
    # Offline and disabled runs never read it (a missing file is no error there),
    # and the path, not the key, is what the run directory keeps.
    cfg = _config(
        tmp_path, "wandb.mode=disabled", f"wandb.api_key_file={tmp_path / 'nope'}"
    )
    Dashboard(cfg, tmp_path / "d").close()
    assert "WANDB_API_KEY" not in os.environ


def test_auto_mode_is_offline_without_api_key(tmp_path, no_credentials):
    assert resolve_mode("auto") == "offline"
    dash = Dashboard(_config(tmp_path, "wandb.mode=disabled"), tmp_path / "d")
    assert dash.mode == "disabled" and dash.run_id is None
    dash.log({"train/x": 1.0}, 1)  # a no-op, not an error
    dash.close()


def test_wandb_file_reader_handles_records_across_blocks(tmp_path, no_credentials):
    """A record larger than a 32 KiB block comes back whole and equal."""
    import wandb

    big = "".join(chr(97 + i % 26) for i in range(100_000))
    run = wandb.init(
        project="p",
        dir=str(tmp_path),
        mode="offline",
        id="reader1",
        config={"big": big, "n": 3},
        settings=wandb.Settings(silent=True),
    )
    for step in range(3):
        run.log({"a/b": step * 0.5, "c": [step, big[:10]]}, step=step)
    finish(run)  # run.finish() returns before the file is complete
    (path,) = tmp_path.glob("wandb/offline-run-*/run-reader1.wandb")
    assert path.stat().st_size > 2 * 32768
    run_id, config, rows = wandb_history(path)
    assert run_id == "reader1"
    assert config["big"] == big and config["n"] == 3
    assert [r["a/b"] for r in rows] == [0.0, 0.5, 1.0]
    assert rows[1]["c"] == [1, big[:10]]
    kinds = [r.WhichOneof("record_type") for r in read_wandb_file(path)]
    assert kinds[0] == "header" and kinds[-1] == "exit"
    bad = tmp_path / "bad.wandb"
    bad.write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.wandb: not a .wandb file"):
        list(read_wandb_file(bad))


def test_rfp_eval_logs_table_curves_and_matches(tmp_path, no_credentials):
    from common.eval_spec import EvalConfig
    from learner.eval.pose import main as eval_main

    out = tmp_path / "eval" / "results.json"
    cfg = EvalConfig(
        data=("synthetic",),
        features=("rootsift",),
        synthetic_pairs=2,
        output=str(out),
        progress=False,
        wandb="offline",
    )
    eval_main(cfg)
    results = json.loads(out.read_text())
    (path,) = (out.parent / "wandb").glob("offline-run-*/run-*.wandb")
    _, config, rows = wandb_history(path)
    assert config["features"] == ["rootsift"]
    row = _by_step(rows)[0]
    files = path.parent / "files"
    table = json.loads((files / row["eval/results"]["path"]).read_text())
    cols = table["columns"]
    got = {(r[0], r[2]): dict(zip(cols, r, strict=True)) for r in table["data"]}
    scene = results["methods"]["rootsift"]["scenes"]["synthetic"]
    assert got["synthetic", "rootsift"]["auc@10"] == pytest.approx(scene["auc"]["10"])
    assert got["synthetic", "rootsift"]["pairs"] == 2
    assert got["mean all", "rootsift"]["auc@20"] == pytest.approx(
        results["mean"]["all"]["auc"]["20"]
    )
    assert row["eval/cumulative_errors"]["_type"] == "image-file"
    assert "eval/auc_curve/all_table" in row
    (key,) = [k for k in row if k.startswith("eval/matches/")]
    assert key == "eval/matches/synthetic/synthetic_000000/rootsift"
    assert row[key]["_type"] == "image-file"
    assert (files / row[key]["path"]).is_file()


@pytest.mark.slow
def test_actor_memory_is_logged_with_the_pictures(tmp_path, ray_local):
    cfg = _config(
        tmp_path,
        "train.workers=2",
        "train.iterations=1",
        "train.val_every=1",
        "wandb.image_every=1",
        "wandb.mode=disabled",
    )
    run_dir = train.main(cfg)
    (line,) = [x for x in _lines(run_dir) if "train/loss_mean" in x]
    # Each actor is a Python process with numpy, OpenCV and PoseLib loaded: tens
    # of MiB at least, and far from tens of GiB.
    for part in ("rollout", "evaluator"):
        rss = line[f"system/{part}_peak_rss_mb_max"]
        assert 30.0 < rss < 20_000.0, part
    assert line["rollout/actor_utilisation"] > 0.0
    assert (run_dir / "images" / "step_000001_matches.png").is_file()

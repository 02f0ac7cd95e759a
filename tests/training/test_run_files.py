"""config.json, log.jsonl and training.png of a run folder (ssconv_jax/training/run_files.py)."""

import json
import math

import pytest

from ssconv_jax.common.config import ConfigError
from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.run_files import (
    CONFIG_FILE,
    LOG_FILE,
    load_run_config,
    log_line,
    plot_log,
    read_log,
    save_run_config,
    truncate_log,
)


def test_run_config_round_trip_is_strict_json(tmp_path):
    cfg = TrainConfig(steps=7, lr=1e-3, clip_norm=1.0, out_dir=str(tmp_path), progress=False)
    meta = {"model": "tiny", "widths": (8, 16), "nan": math.nan, "path": tmp_path}
    path = save_run_config(tmp_path, cfg, meta)
    assert path == tmp_path / CONFIG_FILE
    text = path.read_text()
    assert "NaN" not in text
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON token {c}"))
    cfg2, meta2 = load_run_config(tmp_path)
    assert cfg2 == cfg
    assert meta2 == {"model": "tiny", "widths": [8, 16], "nan": None, "path": str(tmp_path)}
    assert not list(tmp_path.glob("*.tmp"))  # written atomically
    save_run_config(tmp_path, cfg, None)
    assert load_run_config(tmp_path)[1] == {}


def test_log_lines_read_back_skip_torn_lines_and_truncate(tmp_path):
    log = tmp_path / LOG_FILE
    rows = [{"step": 2, "loss": 1.0, "time": 0.5}, {"step": 4, "eval": {"mse": math.inf}},
            {"step": 4, "loss": 0.5, "time": 1.5}, {"step": 6, "loss": 0.25, "time": 2.5}]
    log.write_text("".join(log_line(r) for r in rows) + '{"step": 8, "lo')  # a torn last line
    assert log_line(rows[1]) == '{"step": 4, "eval": {"mse": null}}\n'
    back = read_log(log)
    assert [r["step"] for r in back] == [2, 4, 4, 6] and back[1]["eval"]["mse"] is None
    assert truncate_log(log, 4) == 1.5  # the time of the last line kept
    assert [r["step"] for r in read_log(log)] == [2, 4, 4]
    assert truncate_log(log, 0) == 0.0 and read_log(log) == []
    assert truncate_log(tmp_path / "missing.jsonl", 3) == 0.0


def test_plot_log_draws_loss_and_evals_skipping_nulls(tmp_path):
    log = tmp_path / LOG_FILE
    rows = [{"step": s, "loss": 1.0 / s} for s in (1, 2, 3)]
    rows += [{"step": 2, "eval": {"mse": 0.5, "acc": None}}, {"step": 3, "eval": {"mse": None, "acc": 0.7}}]
    log.write_text("".join(log_line(r) for r in rows))
    png = plot_log(log, tmp_path / "training.png")
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    log.write_text(log_line({"step": 1, "loss": 0.0}))  # a zero loss: linear scale, no eval panel
    assert plot_log(log, tmp_path / "flat.png").stat().st_size > 1000


@pytest.mark.parametrize("text, message", [
    ('{"train": {"steps": 3', "not valid JSON"),
    ('{"meta": {}}', "no 'train' section"),
    ('{"train": {"steps": -1}}', "TrainConfig.steps"),
])
def test_a_broken_config_json_is_named(tmp_path, text, message):
    (tmp_path / CONFIG_FILE).write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_run_config(tmp_path)
    assert str(tmp_path / CONFIG_FILE) in str(info.value)

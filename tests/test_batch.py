"""``vio batch``: plan parsing and grid expansion, content addressing, resume, failed runs, the CLI.

One 3 s synthetic sequence is rendered once for the module; the runs use the
local process pool. The Ray cluster test is in ``test_batch_ray.py``.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from vio.batch.driver import run_plan
from vio.batch.plan import dataset_identity, expand, load_plan
from vio.cli import main
from vio.errors import ConfigError

pytestmark = pytest.mark.slow  # renders sequences and runs the pipeline (CI runs it; -m "not slow" skips)

SECONDS = 3.0


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vio.datasets.synthetic import SynthConfig, generate

    return generate(tmp_path_factory.mktemp("batchseq") / "synth3", SynthConfig(seconds=SECONDS, seed=0,
                                                                                 static_start_s=1.0))


def _plan(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "plan.yaml"
    p.write_text(text)
    return p


def test_grid_expansion_names_and_counts(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b.bag").write_bytes(b"not really a bag")
    plan = _plan(tmp_path, """
sequences: [a, b.bag]
variants:
  default: {}
  nolc: {loop: {enabled: false}}
grid: {frontend.max_features: [150, 240, 400]}
seeds: [0, 1]
repetitions: 2
seconds: 2.5
""")
    p = load_plan(plan)
    assert [s.label for s in p.sequences] == ["a", "b"]
    assert list(p.variants) == [f"{v}/max_features={n}" for v in ("default", "nolc") for n in (150, 240, 400)]
    assert p.variants["nolc/max_features=400"] == {"loop": {"enabled": False}, "frontend": {"max_features": 400}}
    specs = expand(p)
    assert len(specs) == 2 * 6 * 2 * 2
    assert (specs[0].sequence, specs[0].variant, specs[0].seed, specs[0].repetition) == ("a", "default/max_features=150", 0, 0)
    assert "max_features: 400" in specs[-1].config_yaml and "seed: 1" in specs[-1].config_yaml
    assert specs[-1].seconds == 2.5 and p.compare == ("default/max_features=150", "default/max_features=240")


@pytest.mark.parametrize("text, message", [
    ("sequences: [a]\nvariants: {few: {frontend: {max_featurs: 150}}}",
     "variants.few: frontend.max_featurs: unknown key; did you mean 'max_features'?"),
    ("sequences: [a]\ngrid: {frontend.max_featurs: [1, 2]}", "frontend.max_featurs: unknown key"),
    ("sequences: [a]\nvariants: {x: {frontend: {max_features: many}}}", "frontend.max_features: expected an integer"),
    ("sequences: [a]\nseeds: [0, 0]", "seeds: expected a list of distinct integers"),
    ("sequences: [a]\nrepetitions: 0", "repetitions: expected an integer >= 1"),
    ("sequences: [a]\nsecond: 3", "second: unknown plan key; did you mean 'seconds'?"),
    ("sequences: []", "sequences: expected a non-empty list"),
    ("sequences: [a, a]", "sequences[1]: sequence name 'a' is used twice"),
    ("sequences: ['bench:nope']", "sequences[0]: unknown bench sequence 'nope'"),
    ("sequences: [a]\nvariants: {x: {seed: 3}}", "variants.x.seed: seeds are set by the plan's 'seeds' key"),
    ("sequences: [a]\ncompare: [x, y]", "compare: expected two variant names"),
    ("sequences: [a]\neval: {align: banana}", "eval: align: 'banana' is not one of"),
    ("sequences: [a\n", "not valid YAML"),
    ("sequences: [a]\nconfig: nope.yaml", "nope.yaml: config file not found"),
])
def test_bad_plans_fail_with_one_line_naming_the_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    plan = _plan(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_plan(plan)
    assert str(err.value).startswith(str(plan)) and message in str(err.value) and "\n" not in str(err.value)


def test_run_ids_are_content_addresses(tmp_path: Path, seq: Path) -> None:
    base = f"sequences: [{seq}]\nvariants:\n  default: {{}}\n  few: {{frontend: {{max_features: 150}}}}\n"
    ids = [s.run_id for s in expand(load_plan(_plan(tmp_path / "1", base)))]
    assert ids == [s.run_id for s in expand(load_plan(_plan(tmp_path / "2", base)))]
    changed = expand(load_plan(_plan(tmp_path / "3", base.replace("150", "151"))))
    assert changed[0].run_id == ids[0] and changed[1].run_id != ids[1]
    # an override equal to the default is the default configuration: same run
    from vio.config import VioConfig

    default_n = VioConfig().frontend.max_features
    same = expand(load_plan(_plan(tmp_path / "4", base.replace("150", str(default_n)))))
    assert same[1].run_id == ids[0]
    assert expand(load_plan(_plan(tmp_path / "5", base + "seconds: 2\n")))[0].run_id != ids[0]
    assert expand(load_plan(_plan(tmp_path / "6", base + "repetitions: 2\n")))[1].run_id not in ids


def test_dataset_identity_follows_the_content_not_the_place(tmp_path: Path) -> None:
    a = tmp_path / "a" / "mav0" / "cam0"
    a.mkdir(parents=True)
    (a / "data.csv").write_text("#timestamp [ns],filename\n1,1.png\n")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    assert dataset_identity(tmp_path / "a") == dataset_identity(tmp_path / "b")
    (tmp_path / "b" / "mav0" / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n2,2.png\n")
    assert dataset_identity(tmp_path / "a") != dataset_identity(tmp_path / "b")
    assert dataset_identity(tmp_path / "c") == f"missing:{tmp_path / 'c'}"


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_resume_failed_runs_and_the_report(tmp_path: Path, seq: Path) -> None:
    corrupt = tmp_path / "corrupt" / "mav0"
    for name in ("cam0", "cam1", "imu0"):
        (corrupt / name).mkdir(parents=True)
    (corrupt / "cam0" / "sensor.yaml").write_text("T_BS: [unclosed\n")
    plan = _plan(tmp_path, f"""
sequences: [{seq}, {tmp_path / 'missing'}, {tmp_path / 'corrupt'}]
variants:
  default: {{}}
  few: {{frontend: {{max_features: 150}}}}
seeds: [0]
""")
    out = tmp_path / "out"
    # an interrupted plan: it stops after 3 runs
    first = run_plan(plan, out, jobs=2, max_runs=3, quiet=True)
    assert len(first.executed) == 3 and len(first.pending) == 3
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["ok", "ok", "failed", "pending", "pending", "pending"]
    ok = rows[0]
    assert float(ok["ate_m"]) < 0.05 and float(ok["real_time_factor"]) > 0 and float(ok["peak_rss_mb"]) > 0
    assert rows[2]["error"] == f"{tmp_path / 'missing'}: sequence not found"
    run0 = out / ok["run_dir"]
    for name in ("trajectory.txt", "stats.json", "config.yaml", "eval/report.json", "batch.json"):
        assert (run0 / name).is_file(), name
    assert "max_features: 150" in (out / rows[1]["run_dir"] / "config.yaml").read_text()
    stamp = (run0 / "batch.json").stat().st_mtime_ns
    # the next call does only the rest (failed runs are tried again)
    second = run_plan(plan, out, jobs=2, quiet=True)
    assert len(second.executed) == 4 and len(second.skipped) == 2 and not second.pending
    assert (run0 / "batch.json").stat().st_mtime_ns == stamp
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["ok", "ok"] + ["failed"] * 4
    corrupt_err = rows[4]["error"]
    assert str(corrupt / "cam0" / "sensor.yaml") in corrupt_err and "\n" not in corrupt_err
    # a run whose record is gone (a crash before it was written) is done again; keep-failed skips failures
    # (its complete VIO run is reused: only the evaluation is done again)
    run1 = out / rows[1]["run_dir"]
    (run1 / "batch.json").unlink()
    shutil.rmtree(run1 / "eval")
    traj_stamp = (run1 / "trajectory.txt").stat().st_mtime_ns
    third = run_plan(plan, out, quiet=True, retry_failed=False)
    assert third.executed == [rows[1]["run_id"]] and third.records[rows[1]["run_id"]]["vio_run_reused"]
    assert (run1 / "trajectory.txt").stat().st_mtime_ns == traj_stamp and (run1 / "eval" / "report.json").is_file()
    assert _rows(out)[1]["ate_m"] == rows[1]["ate_m"]
    rep = json.loads((out / "report" / "summary.json").read_text())
    assert [(g["sequence"], g["variant"], g["ok"]) for g in rep["groups"]] == [
        ("synth3", "default", 1), ("synth3", "few", 1), ("missing", "default", 0), ("missing", "few", 0),
        ("corrupt", "default", 0), ("corrupt", "few", 0)]
    assert rep["groups"][2]["failed"][0]["error"].endswith("sequence not found")
    md = (out / "report" / "summary.md").read_text()
    assert "## Failed runs (not averaged)" in md and "few vs default" in md
    assert (out / "report" / "plots" / "ate_m.png").is_file() and (out / "report" / "summary.tex").is_file()


def test_the_cli(tmp_path: Path, seq: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = _plan(tmp_path, f"sequences: [{tmp_path / 'missing'}]\nseeds: [0, 1]\n")
    assert main(["-q", "batch", str(plan), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    assert "2 runs (2 distinct)" in capsys.readouterr().out
    assert main(["-q", "batch", str(plan), "--out", str(tmp_path / "out"), "--jobs", "1"]) == 1  # runs failed
    assert "2 failed" in capsys.readouterr().out
    bad = _plan(tmp_path / "bad", "sequences: [a]\nvariants: {x: {frontend: {nope: 1}}}\n")
    assert main(["-q", "batch", str(bad), "--out", str(tmp_path / "out2")]) == 2
    assert "variants.x: frontend.nope: unknown key" in capsys.readouterr().err
    assert not (tmp_path / "out2").exists()

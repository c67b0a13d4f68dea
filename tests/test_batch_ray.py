"""``vio batch --ray`` on a two-node local Ray cluster (head + 1 worker, one CPU each).

The same runs give byte-identical trajectories on the cluster and in the local
pool, and a worker node removed while it runs a task loses nothing: Ray retries
the task on the head, every run ends up recorded once.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import pytest

from vio.batch.driver import run_plan

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vio.datasets.synthetic import SynthConfig, generate

    return generate(tmp_path_factory.mktemp("rayseq") / "synth3", SynthConfig(seconds=3.0, seed=0, static_start_s=1.0))


def _plan(folder: Path, seq: Path, seeds: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "plan.yaml"
    p.write_text(f"sequences: [{seq}]\nvariants:\n  default: {{}}\n  few: {{frontend: {{max_features: 150}}}}\n"
                 f"seeds: {seeds}\n")
    return p


@pytest.mark.slow
def test_a_two_node_cluster_survives_a_lost_worker_and_matches_the_local_pool(tmp_path: Path, seq: Path) -> None:
    from ray.cluster_utils import Cluster

    local = run_plan(_plan(tmp_path / "local", seq, "[0]"), tmp_path / "local" / "out", jobs=2, quiet=True,
                     report=False)
    assert len(local.executed) == 2 and not local.failed

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, logging_level="WARNING", log_to_driver=False)
    head_id = cluster.head_node.node_id
    removed: list[str] = []
    last_worker_result = [0.0]

    def remove_worker_while_busy(rec: dict) -> None:
        if removed:
            return
        if rec["ray_node_id"] != head_id:
            last_worker_result[0] = time.monotonic()
            return
        # a result from the head: the worker node is busy with a run (its first, or the next one it took)
        time.sleep(max(0.0, 5.0 - (time.monotonic() - last_worker_result[0])))
        cluster.remove_node(worker)
        removed.append(rec["run_id"])

    try:
        out = tmp_path / "ray" / "out"
        res = run_plan(_plan(tmp_path / "ray", seq, "[0, 1]"), out, ray=True, quiet=True,
                       on_result=remove_worker_while_busy)
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert removed, "the worker node was never removed"
    assert len(res.executed) == 4 and len(set(res.executed)) == 4 and not res.failed
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(res.executed)  # no leftover temporaries
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok"] * 4 and len({r["run_id"] for r in rows}) == 4
    # every run finished after the removal (the one lost with the worker included) ran on the head
    after = res.executed[res.executed.index(removed[0]) + 1:]
    assert after and {res.records[r]["ray_node_id"] for r in after} == {head_id}
    for rid in local.executed:
        a = (tmp_path / "local" / "out" / "runs" / rid / "trajectory.txt").read_bytes()
        b = (out / "runs" / rid / "trajectory.txt").read_bytes()
        assert a == b and len(a) > 1000

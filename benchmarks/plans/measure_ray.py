"""`vio batch` on a local two-node Ray cluster with a worker node lost mid-plan (a measurement, not a test).

Usage: python benchmarks/plans/measure_ray.py PLAN OUT LOCAL_OUT

Starts a head and one worker node (``ray.cluster_utils.Cluster``, one CPU each) on this machine, runs PLAN
into OUT on it, removes the worker node at the first result from the head (the worker is then busy with a
run), prints every task attempt (Ray's state API, which needs the dashboard packages of ``ray[default]``)
and compares each run's trajectory.txt with the same run of a local-pool batch folder LOCAL_OUT
(``vio batch PLAN --out LOCAL_OUT``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def main(plan: str, out: Path, local: Path) -> int:
    import ray
    from ray.cluster_utils import Cluster

    from vio.batch.driver import run_plan

    t0 = time.monotonic()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, logging_level="WARNING", log_to_driver=False)
    head_id = cluster.head_node.node_id
    print(f"cluster up {time.monotonic() - t0:.1f} s; head {head_id[:8]} worker {worker.node_id[:8]}", flush=True)
    removed: list[float] = []
    last_worker_result = [0.0]

    def on_result(rec: dict) -> None:
        now = time.monotonic() - t0
        print(f"{now:7.1f} s result {rec['run_id'][:8]} seed {rec['seed']} {rec['status']} "
              f"node {rec.get('ray_node_id', '')[:8]} {rec.get('error') or ''}", flush=True)
        if removed:
            return
        if rec.get("ray_node_id") != head_id:
            last_worker_result[0] = now
            return
        # a result from the head: the worker node is running a run (its first, or the next one it took)
        time.sleep(max(0.0, 5.0 - (now - last_worker_result[0])))
        cluster.remove_node(worker)
        removed.append(time.monotonic() - t0)
        print(f"{removed[0]:7.1f} s worker node removed", flush=True)

    try:
        res = run_plan(plan, out, ray=True, on_result=on_result, quiet=True)
        print(f"executed {len(res.executed)} (distinct {len(set(res.executed))}), failed {len(res.failed)}, "
              f"pending {len(res.pending)}, {time.monotonic() - t0:.1f} s")
        try:
            from ray.util.state import list_tasks

            tasks = list_tasks(filters=[("name", "=", "_ray_task")], detail=True, limit=1000)
            for t in sorted(tasks, key=lambda t: (t.task_id, t.attempt_number)):
                print("task", t.task_id[:8], "attempt", t.attempt_number, t.state, "node", (t.node_id or "")[:8],
                      t.error_type or "")
        except Exception as err:  # the state API needs ray[default]
            print(f"no task attempts: {type(err).__name__}: {err}")
    finally:
        ray.shutdown()
        cluster.shutdown()
    same = diff = missing = 0
    for d in sorted((out / "runs").iterdir()):
        a, b = d / "trajectory.txt", local / "runs" / d.name / "trajectory.txt"
        if not b.is_file():
            missing += 1
        elif a.read_bytes() == b.read_bytes():
            same += 1
        else:
            diff += 1
            print("different:", d.name)
    print(f"trajectory.txt byte-identical to the local pool: {same}, different: {diff}, no local run: {missing}")
    return 0 if diff == 0 and not res.failed else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])))

"""Many runs from one plan, locally (process pool) or on a Ray cluster, with multi-run reports.

``vio batch PLAN.yaml --out DIR``: :mod:`vio.batch.plan` parses the plan and gives each
run a content address, :mod:`vio.batch.runner` does one run (VIO + evaluation),
:mod:`vio.batch.executors` runs many (process pool or Ray tasks), :mod:`vio.batch.driver`
keeps ``DIR`` resumable and :mod:`vio.batch.report` writes the multi-run report
(statistics in :mod:`vio.eval.multirun`).
"""

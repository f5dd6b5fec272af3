"""Running many experiments: what ``safe-rl reproduce`` and ``safe-rl sweep`` both use.

What it owns:

* :mod:`~safe_rl.execution.schedule` — lane-compatible experiments grouped into one env and the
  groups ordered by a cost model;
* :mod:`~safe_rl.execution.ray_session` — local Ray started or a cluster joined (``--address``),
  and what a worker needs of the driver;
* :mod:`~safe_rl.execution.engine` — the groups run as Ray tasks, with checkpoints and resumption;
* :mod:`~safe_rl.execution.faults` — what a run on a cluster survives (a lost node, no capacity
  left) and the error naming what it could not finish;
* :mod:`~safe_rl.execution.storage` — ``--out`` as a folder or a URI every node reaches;
* :mod:`~safe_rl.execution.runner` — a planned suite trained and its records written and read
  (one folder per experiment).
"""

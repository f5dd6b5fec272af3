"""What a run on a Ray cluster survives, and the error that names what it could not finish.

A group whose node (or worker process) dies is started again by Ray on another node, up to
:data:`RETRIES` times, and resumes from its last checkpoint. Groups left without any live node
that has a CPU wait :data:`NODE_WAIT_SECONDS` (``--node-wait``) for one to join; then, or once a
group's retries are spent, :class:`ClusterError` ends the run. Everything finished before is
kept, and ``--resume`` continues the rest from their checkpoints.
"""

from __future__ import annotations

#: how often a group is started again after its node or worker process died (Ray's task retries)
RETRIES = 3
#: how long groups may wait for a live node with a CPU before :class:`ClusterError` ends the run
NODE_WAIT_SECONDS = 60.0


class ClusterError(RuntimeError):
    """The cluster cannot finish the run: no live node with a CPU is left, or a group's node died
    more often than :data:`RETRIES`. The message names the unfinished groups; finished ones were
    kept."""

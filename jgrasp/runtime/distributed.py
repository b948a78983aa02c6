"""Joining a multi-process (multi-host) job: ``jax.distributed`` from the launcher's environment.

On CPU, JAX's cross-process collectives run on gloo. Gloo makes its
communicator for a set of devices at the first collective over that set, and
gives up when the other processes have not arrived within 30 s ("Gloo context
initialization failed: ... GetKeyValue() timed out", or a gloo "Connect
timeout"); the collectives after it reuse the communicator and wait as long as
they must. The first such collective of a training run is orbax's
checkpoint-manager barrier, reached only after model init and the input
pipeline's start, which two processes on a loaded machine reach more than 30 s
apart. So :func:`maybe_initialize_distributed` makes the communicator at once,
right after every process has met at a barrier of the coordination service
(which takes a timeout in minutes).
"""

from __future__ import annotations

import logging
import os

import jax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

log = logging.getLogger(__name__)

# How long a process waits for the others at the start: a slow start-up (imports,
# a loaded machine) is not a failure, a process that never comes is.
JOIN_TIMEOUT_S = 600


def launcher_detected(env=os.environ) -> bool:
    """Whether the environment describes a job of more than one process."""
    return bool(
        env.get("JAX_COORDINATOR_ADDRESS")
        or int(env.get("SLURM_NTASKS", "1")) > 1
        or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    )


def maybe_initialize_distributed() -> None:
    """``jax.distributed.initialize()`` when a multi-process launcher is detected.

    Detected: ``JAX_COORDINATOR_ADDRESS`` (with ``JAX_NUM_PROCESSES`` /
    ``JAX_PROCESS_ID``, or a cluster JAX auto-detects), SLURM with more than one
    task, Open MPI with more than one rank. On the CPU backend the processes then
    meet at a barrier and open the collectives' communicator together (see the
    module docstring).
    """
    if jax.distributed.is_initialized() or not launcher_detected():
        return
    env = os.environ
    kwargs = {}
    if "JAX_NUM_PROCESSES" in env:
        kwargs["num_processes"] = int(env["JAX_NUM_PROCESSES"])
    if "JAX_PROCESS_ID" in env:
        kwargs["process_id"] = int(env["JAX_PROCESS_ID"])
    jax.distributed.initialize(initialization_timeout=JOIN_TIMEOUT_S, **kwargs)
    if jax.default_backend() == "cpu":
        open_cpu_collectives()
    log.info("joined a %d-process job as process %d", jax.process_count(), jax.process_index())


def open_cpu_collectives(timeout_s: int = JOIN_TIMEOUT_S) -> None:
    """Every process meets at a coordination-service barrier, then all run one collective.

    The collective spans all devices, so gloo makes its communicator now (module docstring).
    """
    barrier = ocp.multihost.get_barrier_sync_fn()
    barrier(key="jgrasp/open-cpu-collectives", timeout_ms=timeout_s * 1000)
    multihost_utils.sync_global_devices("jgrasp/open-cpu-collectives")

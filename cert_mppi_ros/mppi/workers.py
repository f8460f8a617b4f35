"""Worker processes for the rollouts: blocks 1..W-1 of :class:`~.rollouts.RolloutBlock` on shared memory.

:class:`WorkerPool` runs them in 'spawn'ed processes while the calling process runs block 0: one message
per control step and worker, instead of an OpenMP fork/join per kernel (which stalls whenever another
process holds a core), and no more processes than blocks.
"""

from __future__ import annotations

import multiprocessing.connection
import time
import traceback
from typing import Any

import torch

from ..core.errors import ConfigError
from .config import CostConfig, MppiConfig
from .rollouts import RolloutBlock, SharedBuffers

WORKER_START_TIMEOUT_S = 600.0  # spawning, importing torch and compiling can take minutes on a busy machine


def _worker_main(
    conn: multiprocessing.connection.Connection,
    model: Any,
    cost: CostConfig,
    config: MppiConfig,
    buffers: SharedBuffers,
    index: int,
) -> None:
    """Worker process: build block ``index``, then run it on every message until ``None``.

    A message is the ``reseed`` argument of :meth:`RolloutBlock.run` (an int or ``False``: no reseed); the
    reply is ``("ok", CPU seconds)`` or ``("error", traceback)``."""
    try:
        torch.set_num_threads(1)
        block = RolloutBlock(model, cost, config, buffers, index)
        conn.send(("ready", block.compiled))
    except BaseException as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        try:
            start = time.thread_time()
            block.run(reseed=None if message is False else int(message))
            conn.send(("ok", time.thread_time() - start))  # CPU seconds of this block's rollouts
            if config.prefetch_noise:
                block.draw_next()  # while the calling process weighs the samples and the caller waits
        except BaseException:
            conn.send(("error", traceback.format_exc(limit=3)))


class WorkerPool:
    """Worker processes running blocks 1..W-1 (one :class:`RolloutBlock` each) on the shared ``buffers``;
    the calling process runs block 0 between :meth:`start` and :meth:`wait`.

    Started with the 'spawn' method (safe with torch threads); each worker uses one torch thread. The model
    must be picklable.
    """

    def __init__(self, model: Any, cost: CostConfig, config: MppiConfig, buffers: SharedBuffers) -> None:
        import torch.multiprocessing as mp

        context = mp.get_context("spawn")
        self.connections: list[multiprocessing.connection.Connection] = []
        self.processes: list[Any] = []
        self.last_cpu_s: list[float] = []
        self.indices = list(range(1, config.workers))
        try:
            for index in self.indices:
                parent, child = context.Pipe()
                process = context.Process(
                    target=_worker_main,
                    args=(child, model, cost, config, buffers, index),
                    name=f"mppi-rollouts-{index}",
                    daemon=True,
                )
                process.start()
                child.close()
                self.connections.append(parent)
                self.processes.append(process)
            for index, conn in zip(self.indices, self.connections, strict=True):
                if not conn.poll(WORKER_START_TIMEOUT_S):
                    raise ConfigError(
                        f"MPPI worker {index} did not start within {WORKER_START_TIMEOUT_S:.0f} s"
                    )
                status, detail = conn.recv()
                if status != "ready":
                    raise ConfigError(f"MPPI worker {index} failed to start: {detail}")
        except Exception as exc:
            self.close()
            if isinstance(exc, ConfigError):
                raise
            hint = ""
            if "bootstrapping phase" in str(exc) or isinstance(exc, EOFError):
                hint = (
                    "; worker processes are spawned, so a script that builds the controller must guard its "
                    "entry point with `if __name__ == '__main__':`"
                )
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise ConfigError(
                f"MPPI workers could not start ({type(exc).__name__}: {first_line}){hint}"
            ) from exc

    def _exit_code(self, position: int) -> object:
        return self.processes[position].exitcode

    def start(self, reseed: int | None = None) -> str | None:
        """Signal every worker to run its block once (``reseed``: restart their generators first for that
        controller seed); returns None, or the first error text (a worker that is gone)."""
        for position, conn in enumerate(self.connections):
            try:
                conn.send(False if reseed is None else int(reseed))
            except (OSError, ValueError):
                return f"worker {self.indices[position]} is gone (exit code {self._exit_code(position)})"
        return None

    def wait(self, timeout: float) -> str | None:
        """Wait for every worker's reply (``timeout`` seconds at most each); returns None, or the first
        error text. The CPU seconds each worker spent are left in :attr:`last_cpu_s`."""
        error = None
        self.last_cpu_s = [float("nan")] * len(self.connections)
        for position, conn in enumerate(self.connections):
            index = self.indices[position]
            try:
                if not conn.poll(timeout):
                    error = error or f"worker {index} did not answer within {timeout:g} s"
                    continue
                status, detail = conn.recv()
            except (EOFError, OSError):
                error = error or f"worker {index} exited (exit code {self._exit_code(position)})"
                continue
            if status != "ok":
                error = error or f"worker {index}: {detail}"
            else:
                self.last_cpu_s[position] = float(detail)
        return error

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        for conn in self.connections:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
        for process in self.processes:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)
        for conn in self.connections:
            conn.close()
        self.connections, self.processes = [], []

"""Where the jobs run: a local process pool or Ray tasks, behind one small interface.

A backend runs ``task(spec, key, jobs_dir)`` (the runner's ``execute``) and offers ``submit``,
``wait`` (until at least one job finished), ``result``, ``close`` and ``restart``, and the number
of ``workers`` that may be in flight. Scheduling, caching and resume are in
:mod:`stigmarl.experiments.runner`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stigmarl._child import die_with_parent

__all__ = ["LocalBackend", "RayBackend", "RunError", "check_ray"]

Task = Callable[[dict[str, Any], str, str], dict[str, Any]]
"""What a backend runs: ``task(spec, key, jobs_dir) -> record`` (picklable by reference)."""


class RunError(ValueError):
    """Bad input to ``reproduce`` (existing folder, unreachable cluster, ...)."""


class LocalBackend:
    """A process pool over the machine's cores, one job per worker at a time.

    Workers are forked where the platform can (no re-import of the caller's main module,
    compiled kernels already loaded), spawned elsewhere.
    """

    def __init__(self, workers: int, task: Task) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        self.workers = workers
        self._task = task
        self._pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context(method),
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        )

    def submit(self, spec, key, jobs_dir):
        return self._pool.submit(self._task, spec, key, jobs_dir)

    def wait(self, futures: list, timeout: float | None = None) -> tuple[list, list]:
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as fwait

        done, pending = fwait(futures, timeout=timeout, return_when=FIRST_COMPLETED)
        return list(done), list(pending)

    def result(self, fut) -> dict[str, Any]:
        return fut.result()

    def close(self, abort: bool = False) -> None:
        # on an error or Ctrl-C do not wait for running jobs: the workers die with the runner
        self._pool.shutdown(wait=not abort, cancel_futures=True)

    def restart(self) -> None:
        """A fresh pool after a worker died (the old one is broken for good)."""
        self.close(abort=True)
        self.__init__(self.workers, self._task)


class RayBackend:
    """The same jobs as Ray tasks, on a running cluster or a local Ray instance."""

    def __init__(self, workers: int, address: str | None, task: Task) -> None:
        check_ray(address)
        import ray

        self._ray = ray
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "configure_logging": False,
        }
        if address:
            kwargs["address"] = address
        else:  # a new local instance, never a cluster Ray would find on the machine
            # (RAY_ADDRESS, or another user's `ray start`)
            kwargs.update(address="local", num_cpus=workers)
        src = str(Path(__file__).resolve().parents[2])  # importable even when not installed
        kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": src}}
        try:
            ray.init(**kwargs)
        except Exception as exc:  # noqa: BLE001 - Ray raises many kinds; one line for the user
            first = str(exc).splitlines()[0] if str(exc) else ""
            raise RunError(
                f"--ray-address: cannot start or join Ray ({type(exc).__name__}: {first})"
            ) from None
        self._remote = ray.remote(num_cpus=1)(task)
        # jobs in flight: a cluster's CPUs when joining one, else --workers
        cpus = int(ray.cluster_resources().get("CPU", workers)) if address else workers
        self.workers = max(workers, cpus)

    def submit(self, spec, key, jobs_dir):
        return self._remote.remote(spec, key, jobs_dir)

    def wait(self, futures: list, timeout: float | None = None) -> tuple[list, list]:
        done, pending = self._ray.wait(futures, num_returns=1, timeout=timeout)
        return done, pending

    def result(self, fut) -> dict[str, Any]:
        return self._ray.get(fut)

    def close(self, abort: bool = False) -> None:
        self._ray.shutdown()

    def restart(self) -> None:  # pragma: no cover - Ray restarts its own workers
        pass


def check_ray(address: str | None) -> None:
    """One-line :class:`RunError` unless the Ray backend can start: Ray is installed and
    ``address`` (a running cluster, or None: a local instance) can be reached. Checked before
    a run makes its output folder (:meth:`~stigmarl.experiments.runner.RunOptions.checked`)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise RunError("--backend ray needs Ray: pip install 'stigmarl[ray]'")
    if address:
        _check_reachable(address)


def _check_reachable(address: str) -> None:
    """Fail fast, with one line, when a Ray address cannot be reached."""
    import socket

    host, _, port = address.replace("ray://", "").rpartition(":")
    if not host or not port.isdigit():
        raise RunError(f"--ray-address: {address!r} is not HOST:PORT")
    try:
        with socket.create_connection((host, int(port)), timeout=3):
            pass
    except OSError as exc:
        raise RunError(f"--ray-address: cannot reach {address} ({exc.strerror or exc})") from None

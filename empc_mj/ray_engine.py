"""Runs on Ray: a local Ray of W CPUs (``ray.init(num_cpus=W)``) or an existing cluster
(``--address``), one task per run, each retried once by Ray when it raises or its worker dies.

Ray is the optional extra ``sweep``; without it the caller gets one line saying how to install
it (``import_ray``). Ray's worker processes start with their environment set here, before they
import JAX: each task's CPU devices (``EMPC_MJ_CPU_DEVICES``, ``runtime.use_cpu_cores``) are its
share of the cores, and on a local Ray the workers import this very ``empc_mj`` (a source
checkout or a worktree, not whichever copy is installed).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from .errors import UserError
from .runtime import usable_cores

INSTALL_HINT = "pip install 'empc-mj[sweep]' (or pip install 'ray>=2.40')"
RETRIES = 1     # once more after a raise or a dead worker; then the run is reported as failed
_STARTED_DEVICES: dict = {}    # what the Ray this process started gave each task


def import_ray():
    try:
        import ray
    except ImportError:
        raise UserError(f"this needs Ray, the optional extra 'sweep': {INSTALL_HINT}") from None
    return ray


def devices_per_task(workers: int, address: str | None) -> int:
    """A local task's share of this machine's cores; one on a cluster (a task per CPU)."""
    return 1 if address else max(1, usable_cores() // workers)


def check_workers(workers) -> int | None:
    """W, or None: this machine's cores locally, the cluster's CPUs with --address."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise UserError(f"--workers must be an integer >= 1, got {workers!r}")
    return workers


class RayEngine:
    """``with RayEngine(workers, address) as engine: engine.run(fn, payloads)``."""

    def __init__(self, workers: int | None = None, address: str | None = None):
        self.ray = import_ray()
        self.address = address
        self.workers = check_workers(workers)
        self.devices = None
        self.started = False

    def __enter__(self) -> "RayEngine":
        if self.ray.is_initialized():     # a caller's own Ray: used as it is, left running
            self.devices = _STARTED_DEVICES.get("per_task")
        else:
            if self.workers is None and not self.address:
                self.workers = usable_cores()
            self.devices = devices_per_task(self.workers or 1, self.address)
            self._start()
            self.started = True
            _STARTED_DEVICES["per_task"] = self.devices
        if self.workers is None:          # as many runs in flight as the Ray has CPUs
            self.workers = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        return self

    def _start(self) -> None:
        # A failed attempt's traceback is not printed as Ray retries it: the run's row reports
        # the last attempt's error in one line.
        os.environ.setdefault("RAY_enable_output_error_log_if_still_retry", "0")
        env = {"EMPC_MJ_CPU_DEVICES": str(self.devices)}
        if "EMPC_MJ_CACHE_DIR" in os.environ:
            env["EMPC_MJ_CACHE_DIR"] = os.environ["EMPC_MJ_CACHE_DIR"]
        kwargs = dict(runtime_env={"env_vars": env}, log_to_driver=False,
                      include_dashboard=False, logging_level="ERROR")
        if self.address:
            kwargs["address"] = self.address
        else:
            source = str(Path(__file__).resolve().parent.parent)
            env["PYTHONPATH"] = os.pathsep.join(
                p for p in (source, os.environ.get("PYTHONPATH", "")) if p)
            kwargs["num_cpus"] = self.workers
        try:
            with warnings.catch_warnings():   # Ray forks its daemons once, before any JAX work
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                        category=RuntimeWarning)
                self.ray.init(**kwargs)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            where = self.address or "a local Ray"
            raise UserError(f"cannot start Ray on {where}: {str(exc).splitlines()[0]}") from None

    def __exit__(self, *exc) -> None:
        if self.started:
            self.ray.shutdown()
            _STARTED_DEVICES.clear()

    def info(self) -> dict:
        return {"name": "ray", "version": self.ray.__version__,
                "address": self.address or "local", "workers": self.workers,
                "cpu_devices_per_task": self.devices}

    def run(self, fn, payloads: list, progress: bool = True, desc: str = "runs"):
        """Yield (index, value, None) or (index, None, one-line error) as the tasks of
        ``fn(*payload)`` end, at most ``workers`` in flight, a bar counting them."""
        from tqdm import tqdm
        task = self.ray.remote(num_cpus=1, max_retries=RETRIES, retry_exceptions=True)(fn)
        pending = list(enumerate(payloads))[::-1]
        flying: dict = {}
        bar = tqdm(total=len(payloads), unit="run", desc=desc, disable=not progress)
        try:
            while pending or flying:
                while pending and len(flying) < self.workers:
                    index, payload = pending.pop()
                    flying[task.remote(*payload)] = index
                done, _ = self.ray.wait(list(flying), num_returns=1)
                for ref in done:
                    index = flying.pop(ref)
                    try:
                        value, error = self.ray.get(ref), None
                    except Exception as exc:     # noqa: BLE001 - reported in the run's row
                        value = None
                        error = f"{one_line(exc)} (tried {RETRIES + 1} times)"
                    bar.update(1)
                    yield index, value, error
        finally:
            for ref in flying:                  # Ctrl-C: the runs still in flight stop
                self.ray.cancel(ref, force=True)
            bar.close()


def one_line(exc: BaseException) -> str:
    """A task's failure in one line: the exception the run raised, or how its worker died."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".strip().rstrip(":")

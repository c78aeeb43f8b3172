"""Real servers and workers for the tests: uvicorn in a thread, ``panoloc serve`` and
``python -m workers.ingest`` in subprocesses, all on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.support import REPO_ROOT


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _proc_status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


class ThreadedServer:
    """An ASGI app served by uvicorn in a daemon thread of this process."""

    def __init__(self, app, start_timeout_s: float = 30.0, settings=None):
        """``settings``: served as ``panoloc serve`` does, with the connection guard of
        `app.server` (else plain uvicorn)."""
        import uvicorn

        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        if settings is not None:
            from app.server import uvicorn_config

            config = uvicorn_config(app, settings, "127.0.0.1", self.port, log_level="warning")
        else:
            config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + start_timeout_s
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)

    def stop(self, timeout_s: float = 15.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=timeout_s)


class ServerProcess:
    """``panoloc serve`` on 127.0.0.1:<free port> in a subprocess, stopped on exit."""

    def __init__(self, env: dict[str, str], with_worker: bool = False, log_path: Path | None = None,
                 cwd: Path | None = None, open_files_soft_limit: int | None = None):
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        # The console script of the package (installed next to this interpreter).
        script = Path(sys.executable).with_name("panoloc")
        cmd = [str(script), "serve", "--host", "127.0.0.1", "--port", str(self.port)]
        if with_worker:
            cmd.append("--with-worker")
        self.log_path = log_path
        self._log = open(log_path, "wb") if log_path else subprocess.DEVNULL
        # Not the repository root: a developer's `.env` there must not leak into the test.
        cwd = cwd or Path(env["PANOLOC_DATA_DIR"]).parent
        # importable_env: this checkout's code, even when the console script was installed
        # (editable) from another checkout.
        preexec_fn = None
        if open_files_soft_limit is not None:  # as a system whose default `ulimit -n` is low
            import functools
            import resource

            # Everything computed here: the child between fork and exec only makes one call.
            hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
            preexec_fn = functools.partial(resource.setrlimit, resource.RLIMIT_NOFILE,
                                           (open_files_soft_limit, hard))
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=importable_env(env), stdout=self._log,
                                     stderr=subprocess.STDOUT,
                                     preexec_fn=preexec_fn)  # noqa: PLW1509 (see above)

    def open_files_soft_limit(self) -> int:
        """The server process's soft RLIMIT_NOFILE now."""
        for line in Path(f"/proc/{self.proc.pid}/limits").read_text().splitlines():
            if line.startswith("Max open files"):
                return int(line.split()[3])
        raise KeyError("Max open files")

    def open_files(self) -> int:
        """File descriptors the server process holds now."""
        return len(os.listdir(f"/proc/{self.proc.pid}/fd"))

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log_tail()}")
            try:
                response = httpx.get(self.base_url + "/readyz", timeout=2.0)
                if response.status_code == 200:
                    return
                last = response.text
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(0.25)
        raise TimeoutError(f"server not ready after {timeout_s}s: {last}; {self.log_tail()}")

    def log_tail(self, n_chars: int = 3000) -> str:
        if self.log_path and self.log_path.exists():
            return self.log_path.read_text(errors="replace")[-n_chars:]
        return ""

    def peak_rss_kib(self) -> int:
        return _proc_status_kib(self.proc.pid, "VmHWM")

    def rss_kib(self) -> int:
        return _proc_status_kib(self.proc.pid, "VmRSS")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def worker_command(worker_args: list[str], slow_s: float | None = None) -> list[str]:
    """The command line of a worker subprocess: ``python -m workers.ingest``, or with
    ``slow_s`` the test launcher `tests.support.slow_worker` (which sleeps that long inside
    each job, so that a test can kill it there)."""
    if slow_s is None:
        return [sys.executable, "-m", "workers.ingest", *worker_args]
    return [sys.executable, "-m", "tests.support.slow_worker", str(slow_s), *worker_args]


def importable_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` with this checkout first on PYTHONPATH, so that a subprocess started outside
    it still imports the code under test (and the `tests` package)."""
    path = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return {**env, "PYTHONPATH": path}


class WorkerProcess:
    """A worker in a subprocess (its log in ``log_path``); ``slow_s``: see `worker_command`."""

    def __init__(self, env: dict[str, str], log_path: Path, slow_s: float | None = None):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            worker_command(["--worker-id", log_path.stem], slow_s),
            cwd=Path(env["PANOLOC_DATA_DIR"]).parent, env=importable_env(env),
            stdout=self._log, stderr=subprocess.STDOUT,
        )
        self.worker_id = log_path.stem

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if not self._log.closed:
            self._log.close()

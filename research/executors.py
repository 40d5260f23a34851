"""Where the cells of an evaluation or of the learning curves run: a local process pool, or Ray
(a cluster, or a local one). A cell is a module-level function that reads its data files and
writes its results under an output folder. On Ray it runs in a scratch folder on whichever
machine takes it, with the files it reads shipped to it and the files it writes shipped back to
the driver, which writes them where the local executor would: so a run cut short resumes from
the files written, on either executor, and both give the same numbers (the same seeds, the same
draws).

A failed cell is retried `retries` times, then reported by name with its error while the others
go on.
"""

import socket
import tempfile
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path


class ExecutorError(SystemExit):
    """A cluster that cannot be used: one line, exit status 2 under `fastadapt`."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


@dataclass
class Cell:
    name: str  # how progress and failures name it
    fn: Callable  # a module-level function: fn(**kwargs), with kwargs["out"] the output folder
    kwargs: dict
    data: tuple[str, ...] = ()  # kwargs holding paths of data files it reads
    inputs: Callable[[Path], list[Path]] = lambda out: []  # files under out it reads, if there
    after: str | None = None  # a cell whose files it needs, run first
    gpus: float = 0.0


@dataclass
class Report:
    results: dict = field(default_factory=dict)  # name → what fn returned
    failed: dict = field(default_factory=dict)  # name → "ErrorType: message"


def run(
    cells: list[Cell],
    out: str,
    executor: str = "local",
    jobs: int = 1,
    address: str | None = None,
    retries: int = 2,
    progress: bool = True,
) -> Report:
    engine = _Ray(out, address) if executor == "ray" else _Local(out, jobs)
    report, tries = Report(), {c.name: 0 for c in cells}
    waiting, running = list(cells), {}
    bar = _bar(len(cells), progress)
    try:
        while waiting or running:
            for c in [c for c in waiting if c.after is None or c.after in report.results or c.after in report.failed]:
                if len(running) >= engine.slots:
                    break
                waiting.remove(c)
                running[engine.submit(c)] = c
            for future in engine.wait(list(running)):
                c = running.pop(future)
                try:
                    report.results[c.name] = engine.result(future)
                except Exception as e:  # noqa: BLE001 - any error of a cell is that cell's failure
                    tries[c.name] += 1
                    if tries[c.name] <= retries:
                        waiting.insert(0, c)
                        continue
                    report.failed[c.name] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                bar.update(1)
                bar.set_postfix(running=len(running), failed=len(report.failed))
    finally:
        bar.close()
        engine.close()
    return report


def _bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="cell", disable=not enabled, dynamic_ncols=True)


class _Local:
    """A process pool on this machine (one torch thread a cell); the cells write under `out`."""

    def __init__(self, out: str, jobs: int):
        self.slots = max(1, jobs)
        self.pool = ProcessPoolExecutor(self.slots)

    def submit(self, c: Cell):
        return self.pool.submit(c.fn, **c.kwargs)

    def wait(self, futures):
        return wait(futures, return_when=FIRST_COMPLETED).done

    def result(self, future):
        return future.result()

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """One Ray task a cell, with its resources declared (one CPU, or the GPU it asks for)."""

    def __init__(self, out: str, address: str | None):
        try:
            import ray
        except ModuleNotFoundError:
            raise ExecutorError("--executor ray needs Ray: pip install '.[ray]'") from None
        self.ray, self.out = ray, Path(out)
        if address and address != "auto" and not address.startswith("ray://"):
            _reachable(address)
        self.owned = not ray.is_initialized()  # then this run connects, and disconnects at the end
        if self.owned:
            root = str(Path(__file__).resolve().parent.parent)  # this checkout, for a local cluster's workers
            try:
                ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": root}})
            except ConnectionError as e:
                raise ExecutorError(f"cannot reach the Ray cluster at {address}: {e}") from None
        self.slots = 10**9  # Ray queues tasks by their resources
        self.task = ray.remote(max_retries=0)(_in_scratch)
        self.pending: dict = {}

    def submit(self, c: Cell):
        files = {str(p.relative_to(self.out)): p.read_bytes() for p in c.inputs(self.out) if p.exists()}
        data = {k: Path(c.kwargs[k]).read_bytes() for k in c.data}
        kwargs = {k: v for k, v in c.kwargs.items() if k not in c.data and k != "out"}
        return self.task.options(num_cpus=1, num_gpus=c.gpus).remote(c.fn, kwargs, files, data)

    def wait(self, futures):
        done, _ = self.ray.wait(futures, num_returns=1)
        return done

    def result(self, future):
        value, written = self.ray.get(future)
        for rel, content in written.items():  # where the local executor writes them, whole or not at all
            path = self.out / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".part")
            tmp.write_bytes(content)
            tmp.replace(path)
        return value

    def close(self):
        # A driver left connected to a cluster that later stops ends its own process (Ray's GCS
        # timeout): disconnect now.
        if self.owned:
            self.ray.shutdown()


def _in_scratch(fn: Callable, kwargs: dict, files: dict[str, bytes], data: dict[str, bytes]):
    """Run a cell in a scratch folder: the files it reads put there first, its data files beside
    them; returns (its result, the files it wrote or changed)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        out = root / "out"
        for rel, content in files.items():
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            (out / rel).write_bytes(content)
        for k, content in data.items():
            (root / f"{k}.npz").write_bytes(content)
        value = fn(out=str(out), **kwargs, **{k: str(root / f"{k}.npz") for k in data})
        written = {}
        for path in out.rglob("*"):
            if path.is_file():
                rel = str(path.relative_to(out))
                content = path.read_bytes()
                if files.get(rel) != content:
                    written[rel] = content
        return value, written


def _reachable(address: str) -> None:
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=5).close()
    except (OSError, ValueError) as e:
        raise ExecutorError(f"cannot reach the Ray cluster at {address} ({e.__class__.__name__}: {e})") from None

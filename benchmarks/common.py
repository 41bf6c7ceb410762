"""What every benchmark shares: the record of the code and the machine it measured, timing with the
garbage collector paused, order statistics, markdown tables, and the results it writes.

The benchmarks run as scripts (``python benchmarks/bench_*.py``), so this folder is on ``sys.path``
and they ``import common``. Each keeps its own output format (results JSON keys are read by people
and docs); where two benchmarks record a figure differently, the helper takes a parameter.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import gc
import hashlib
import json
import os
import platform
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS_DIR = ROOT / "benchmarks" / "results"
"""Where a full run writes ``STEM.md`` and ``STEM.json`` (the committed results)."""

T = TypeVar("T")


# ----------------------------------------------------------------------------- the code measured
def git(*cmd: str, cwd: Path = ROOT) -> str | None:
    """``git CMD`` in ``cwd``, its stripped output; None outside a checkout or without git."""
    try:
        out = subprocess.run(["git", *cmd], cwd=cwd, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def source_digest(package: str, *, root: Path = ROOT) -> str:
    """First 16 hex digits of the sha256 of ``root/package/**/*.py`` (relative paths and contents)."""
    digest = hashlib.sha256()
    for f in sorted((root / package).rglob("*.py")):
        digest.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return digest.hexdigest()[:16]


def source_info(package: str, *, root: Path = ROOT) -> dict:
    """Git commit of the checkout at ``root``, whether ``package`` differs from it, and a hash of its
    sources: ``{"git_commit", f"{package}_modified", f"{package}_sha256"}``."""
    status = git("status", "--porcelain", "--", package, cwd=root)
    return {
        "git_commit": git("rev-parse", "--short", "HEAD", cwd=root),
        f"{package}_modified": None if status is None else bool(status),
        f"{package}_sha256": source_digest(package, root=root),
    }


# ---------------------------------------------------------------------------------- the machine
def machine_info(**extra: object) -> dict:
    """The machine every benchmark records: cores this process may use (``nproc``), the machine's
    cores, platform, processor, Python; then ``extra`` (each benchmark's versions and settings)."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = os.cpu_count()
    return {
        "nproc": affinity,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": processor(),
        "python": sys.version.split()[0],
        **extra,
    }


def processor() -> str:
    """``platform.processor()``, or the machine type where it is empty (most Linux systems)."""
    return platform.processor() or platform.machine()


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` ("" where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def thread_env(names: Iterable[str]) -> dict[str, str]:
    """Those of the thread-count variables ``names`` (OMP_NUM_THREADS, …) that are set."""
    return {k: os.environ[k] for k in names if k in os.environ}


def utc_stamp() -> str:
    """Now, as the results record it: ``YYYY-MM-DD HH:MM UTC``."""
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------- timing
@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """The garbage collector off inside the block (as ``timeit`` does), back to its state after."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def timed(fn: Callable[[], T]) -> tuple[float, T]:
    """Wall time (s, ``time.perf_counter``) of one call and its result, garbage collector paused."""
    with gc_paused():
        t0 = time.perf_counter()
        out = fn()
        return time.perf_counter() - t0, out


# ------------------------------------------------------------------------------------ statistics
STATS = ("n", "p50", "p90", "p99", "max", "mean")


def summary(
    values: Sequence[float] | np.ndarray,
    stats: Sequence[str] = STATS,
    *,
    unit: str = "ms",
    scale: float = 1.0,
    empty: float | None = None,
    method: str = "linear",
) -> dict:
    """Order statistics of ``values × scale``, keyed ``f"{stat}_{unit}"`` (just ``stat`` when ``unit``
    is "", and ``"n"`` always), in the order of ``stats``.

    ``stats``: ``"n"`` (count), ``"median"`` (``np.median``), ``"pQ"`` (``np.percentile(…, Q,
    method=method)``, e.g. ``"p99"``), ``"max"``, ``"mean"``. With no values every statistic but
    ``n`` is ``empty``. ``scale`` converts units before the statistics, e.g. 1e3 for s → ms, 1e-3
    for ns → µs.

    >>> summary([0.001, 0.002, 0.003], ("n", "median", "max"), scale=1e3)
    {'n': 3, 'median_ms': 2.0, 'max_ms': 3.0}
    """
    a = np.asarray(values, float) * scale
    out: dict = {}
    for stat in stats:
        key = stat if stat == "n" or not unit else f"{stat}_{unit}"
        if stat == "n":
            out[key] = int(a.size)
        elif not a.size:
            out[key] = empty
        elif stat == "median":
            out[key] = float(np.median(a))
        elif stat == "max":
            out[key] = float(a.max())
        elif stat == "mean":
            out[key] = float(a.mean())
        elif stat.startswith("p"):
            out[key] = float(np.percentile(a, float(stat[1:]), method=method))
        else:
            raise ValueError(f"unknown statistic {stat!r}: use n, median, max, mean or pQ (e.g. p99)")
    return out


# ---------------------------------------------------------------------------------------- output
def md_table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A GitHub markdown table (every column left-aligned, ``|---|``); cells through ``str``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def verdict(ok: bool) -> str:
    """A target's result as the tables show it."""
    return "PASS" if ok else "MISS"


def to_jsonable(obj: object) -> object:
    """``obj`` with numpy arrays and scalars as lists and numbers, tuples as lists, string keys, and
    non-finite floats as None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def results_dir(output: Path | None, quick: bool) -> Path | None:
    """Where to write: ``--output`` if given, else nothing for a quick run (its numbers are a smoke
    check, not results), else :data:`RESULTS_DIR`."""
    if output is not None:
        return output
    return None if quick else RESULTS_DIR


def write_results(
    out_dir: Path | None,
    stem: str,
    md: str,
    res: dict,
    *,
    indent: int = 2,
    log: Callable[[str], None] = print,
) -> None:
    """``OUT_DIR/STEM.md`` and ``STEM.json`` (nothing when ``out_dir`` is None). ``indent``: of the
    JSON (the vision results use 1); ``log``: where the line naming the files goes."""
    if out_dir is None:
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.md").write_text(md)
    (out_dir / f"{stem}.json").write_text(json.dumps(res, indent=indent) + "\n")
    log(f"wrote {out_dir / f'{stem}.md'} and {out_dir / f'{stem}.json'}")

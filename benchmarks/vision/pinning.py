"""One core: the entry point re-executes itself pinned to one core with one BLAS/OpenMP thread, and
records how (the machine part of ``vision.json``).

:func:`pin_to_one_core` runs before numpy is imported, so this module imports only the standard
library at the top (and common, cv2, numpy inside :func:`machine_info`).
"""

from __future__ import annotations

import os
import platform
import shutil
import sys

PIN_ENV = "BENCH_VISION_PINNED"
"""Set in the re-executed process: how it was pinned (the results record it as ``pinned_by``)."""
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def pin_to_one_core(argv: list[str], *, env_var: str = PIN_ENV) -> None:
    """Re-run this script on one core (taskset), with one BLAS/OpenMP thread, before numpy loads;
    the re-executed process has ``env_var`` set to how it was pinned."""
    if os.environ.get(env_var) or "--no-pin" in argv:
        return
    core = argv[argv.index("--core") + 1] if "--core" in argv else "0"
    env = dict(os.environ)
    env.update({v: "1" for v in THREAD_VARS})
    taskset = shutil.which("taskset")
    if taskset:
        env[env_var] = f"taskset -c {core}"
        os.execve(taskset, [taskset, "-c", core, sys.executable, *argv], env)
    os.sched_setaffinity(0, {int(core)})
    env[env_var] = f"os.sched_setaffinity({{{core}}})"
    os.execve(sys.executable, [sys.executable, *argv], env)


def machine_info() -> dict:
    """The machine of a pinned run: ``nproc`` is the machine's cores (``os.cpu_count()``, not the one
    this process may use: that is ``affinity``), how it was pinned, the thread settings, versions and
    the load average at the start."""
    import cv2
    import numpy as np
    import scipy

    import common  # benchmarks/common.py (the entry point's folder is on sys.path)

    return {
        "nproc": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "pinned_by": os.environ.get(PIN_ENV, "not pinned (--no-pin)"),
        "thread_env": common.thread_env(THREAD_VARS),
        "cv2_threads": cv2.getNumThreads(),
        "cpu": common.cpu_model() or common.processor(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "opencv": cv2.__version__,
        "loadavg_start": list(os.getloadavg()),
    }

"""JAX's persistent compilation cache, switched on where a job starts (the experiment scripts, the study's run).

A train step of the base towers is slow to compile on a GPU (docs/results.md). The paper's study
(``eval.study``) compiles the same step for variants of one caption kind and regression setting (``fgcltp_notoken``
and ``cltp_reg``, say), and every resumed run of a time-sliced job compiles it again; with the cache on, those
compiles are read from disk, and a study can compile its next run ahead (``loop.compile_ahead``).
The cache is process-wide JAX configuration, so it is set where a process starts (the scripts'
``main``, ``eval.study.run``), never inside ``train``.
"""

from __future__ import annotations

from pathlib import Path

import jax

FAST_COMPILE_OPTIONS = {"xla_backend_optimization_level": 0}
"""``jax.jit(..., compiler_options=FAST_COMPILE_OPTIONS)``: XLA's backend at optimisation level 0, for
programs whose compile costs more than their runs (a model's one-off init, tiny networks on a CPU):
about half the compile time, slower code. Not inside a trace: a nested jit takes no compile options."""


def enable(directory: str | Path | None) -> Path | None:
    """Cache compiled programs under ``directory`` (None or "" leaves the cache off)."""
    if not directory:
        return None
    path = Path(directory).expanduser().absolute()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Keep every program that took a second or more to compile, whatever its size.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def active() -> Path | None:
    """The folder JAX's persistent cache writes to in this process, or None where it is off."""
    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) if folder else None


def mapped_regions() -> tuple[int, int] | None:
    """(memory regions this process maps, the most Linux allows it), or None off Linux."""
    try:
        with open("/proc/self/maps") as maps:
            used = sum(1 for _ in maps)
        return used, int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return None


def release_programs(above: float = 0.5) -> bool:
    """Drop every compiled program this process holds (``jax.clear_caches``) once it maps more than
    ``above`` of the memory regions Linux allows a process; returns whether it did. Called between the
    independent jobs of a long study: on the CPU one compiled MJX rollout maps about 3,000 regions, one
    variant's evaluation about as many, and the limit is usually 65,530, past which compiling aborts the
    process ("LLVM ERROR: Unable to allocate section memory"). A program needed again is compiled again,
    or read back from the persistent cache where it is on."""
    regions = mapped_regions()
    if regions is None or regions[0] <= above * regions[1]:
        return False
    jax.clear_caches()
    return True

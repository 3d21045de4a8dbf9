"""Real-time set-up of the loop's process: SCHED_FIFO, CPU affinity, mlockall, and
/dev/cpu_dma_latency held at 0. Each is tried, and what was not permitted is said plainly.

Where the daemon owns its process (`rtctl run`), its other threads go SCHED_FIFO too, at
priority 1: the GIL is shared, and a SCHED_OTHER thread that held it while any busy process
had its CPU would stall the loop thread waiting for it (priority inversion). At 1 they
still yield to every other real-time task: PREEMPT_RT's IRQ threads (50), the simulated
devices (70).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import threading
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2
HELPER_PRIORITY = 1


@dataclass
class RealtimeState:
    fifo: bool = False
    mlocked: bool = False
    dma_latency_fd: int | None = None
    cpu: int | None = None
    helpers_fifo: int = 0  # the process's other threads made SCHED_FIFO HELPER_PRIORITY
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"SCHED_FIFO {'on' if self.fifo else 'off'}",
                 f"mlockall {'on' if self.mlocked else 'off'}",
                 f"cpu_dma_latency {'0' if self.dma_latency_fd is not None else 'not held'}"]
        if self.cpu is not None:
            parts.append(f"pinned to CPU {self.cpu}")
        if self.helpers_fifo:
            n = self.helpers_fifo
            parts.append(f"the process's {n} other thread{'s' * (n != 1)} SCHED_FIFO "
                         f"{HELPER_PRIORITY}")
        return ", ".join(parts) + ("; " + "; ".join(self.notes) if self.notes else "")

    def release(self) -> None:
        if self.dma_latency_fd is not None:
            os.close(self.dma_latency_fd)
            self.dma_latency_fd = None


def enter_realtime(priority: int, cpu: int = -1, enable: bool = True,
                   whole_process: bool = False) -> RealtimeState:
    """The calling thread (the loop's) real time; with whole_process (the process is the
    daemon's alone), its other threads SCHED_FIFO HELPER_PRIORITY, and the threads they start
    inherit that."""
    state = RealtimeState()
    if not enable:
        state.notes.append("real-time set-up skipped (lockstep or --no-realtime)")
        return state
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            state.cpu = cpu
        except OSError as exc:
            state.notes.append(f"CPU affinity {cpu} not set: {exc.strerror}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        state.fifo = True
    except OSError as exc:
        state.notes.append(
            f"SCHED_FIFO priority {priority} not permitted ({exc.strerror}; needs "
            "CAP_SYS_NICE or LimitRTPRIO, and on CONFIG_RT_GROUP_SCHED kernels an RT budget "
            "for the cgroup): running SCHED_OTHER")
    if state.fifo and whole_process:
        state.helpers_fifo = _other_threads_fifo(HELPER_PRIORITY, state.notes)
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        state.mlocked = True
    else:
        state.notes.append(f"mlockall not permitted ({os.strerror(ctypes.get_errno())}; needs "
                           "CAP_IPC_LOCK or LimitMEMLOCK=infinity): pages may be swapped")
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, struct.pack("i", 0))
        state.dma_latency_fd = fd  # held open: the request lasts as long as the fd
    except OSError as exc:
        state.notes.append(f"/dev/cpu_dma_latency not held at 0 ({exc.strerror}): deep "
                           "C-states may add wake-up latency")
    return state


def _other_threads_fifo(priority: int, notes: list[str]) -> int:
    own, done = threading.get_native_id(), 0
    for tid in map(int, os.listdir("/proc/self/task")):
        if tid == own:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done += 1
        except ProcessLookupError:
            pass  # ended since the listing
        except OSError as exc:
            notes.append(f"thread {tid} not made SCHED_FIFO {priority} ({exc.strerror})")
    return done


def freeze_heap() -> None:
    """After start-up: everything allocated so far is never scanned by the GC again."""
    gc.collect()
    gc.freeze()

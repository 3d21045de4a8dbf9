"""What a recording holds: `rtctl record info` and `rtctl plot` (the paper's Figure 4)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.config import SupervisorParams
from rtctl.errors import UnavailableError
from rtctl.telemetry import schema
from rtctl.telemetry.recorder import RecordingError, read_recording

# The fields each command reads, by topic: a recording without one is refused naming it.
INFO_NEEDS = {"/events": ("t_s", "kind", "text")}
PLOT_NEEDS = {"/state": ("t_s", "x_c_m", "theta_rad", "xPx"),
              "/command": ("t_s", "torque_cmd_Nm", "torque_actual_Nm"),
              "/events": ("kind",), "/gains": ("tau_inv",)}


def load(path: str | Path, need: dict[str, tuple[str, ...]]
         ) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    by_topic: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    for topic, t_ns, msg in read_recording(path, need):
        by_topic.setdefault(topic, []).append((t_ns, msg))
    return by_topic


def info(path: str | Path) -> str:
    data = load(path, INFO_NEEDS)
    if not data:
        return f"{path}: no messages (an empty recording, or one cut short before its first chunk)"
    times = [t for msgs in data.values() for t, _ in msgs]
    lines = [f"{path}", f"duration {(max(times) - min(times)) / 1e9:.3f} s, "
                        f"{sum(len(m) for m in data.values())} messages"]
    for topic in sorted(data):
        lines.append(f"  {topic:10s} {len(data[topic]):8d} messages")
    events = [m for _, m in data.get("/events", [])]
    kinds = Counter(e["kind"] for e in events)
    lines.append("events: " + (", ".join(f"{k} {n}" for k, n in sorted(kinds.items()))
                               or "none"))
    for e in events:
        if e["kind"] in ("fault", "recording", "dropped"):
            lines.append(f"  {schema.when(e)} {e['kind']}: {e['text']}")
    faults = [e for e in events if e["kind"] == "fault"]
    lines.append(f"faults: {len(faults)}")
    return "\n".join(lines)


def entered_at(t: np.ndarray, xPx: np.ndarray, bound: float) -> float | None:
    """The time (s) after which x'Px stays within the bound; None if it ends outside."""
    if len(t) == 0:
        return None
    outside = np.nonzero(xPx > bound)[0]
    if len(outside) == 0:
        return float(t[0])
    return float(t[outside[-1] + 1]) if outside[-1] + 1 < len(t) else None


def release_s(state: list[dict[str, Any]]) -> float:
    """The time (s) of the first RUNNING /state message, the release, from which the demo's
    summary counts; the first message's where none ran."""
    return next((m["t_s"] for m in state if m.get("mode") == "RUNNING"), state[0]["t_s"])


def plot(path: str | Path, out: str | Path, limits: SupervisorParams | None = None) -> Path:
    """Cart position, stick angle, torque and x'Px against time, as in Figure 4.

    The recording holds the loop's estimate x̂, not the true state: every state panel is
    x̂ (the demo's summary gives when the simulator's true state entered the bound too)."""
    try:
        import matplotlib
    except ImportError:
        raise UnavailableError("rtctl plot needs matplotlib, which the daemon's install leaves "
                               "out: pip install 'rtctl[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    limits = limits or SupervisorParams()
    data = load(path, PLOT_NEEDS)
    state = [m for _, m in data.get("/state", [])]
    cmd = [m for _, m in data.get("/command", [])]
    if not state:
        raise RecordingError(f"{path}: no /state messages to plot")
    t0 = release_s(state)
    t = np.array([m["t_s"] for m in state]) - t0
    gains = [m for _, m in data.get("/gains", [])]
    tau_inv = gains[-1]["tau_inv"] if gains else None
    fig, ax = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    ax[0].plot(t, [m["x_c_m"] for m in state], lw=0.8, label="x_c (estimate)")
    for y, style, name in ((0.15, "k-", "track end"), (limits.hard_track_m, "r--", "hard limit"),
                           (limits.soft_track_m, "y--", "soft limit")):
        ax[0].axhline(y, color=style[0], ls=style[1:], lw=0.8, label=name)
        ax[0].axhline(-y, color=style[0], ls=style[1:], lw=0.8)
    ax[0].set_ylabel("cart position x_c (m)")
    ax[1].plot(t, [m["theta_rad"] for m in state], lw=0.8, label="theta (estimate)")
    for s in (1, -1):
        ax[1].axhline(s * limits.stick_angle_rad, color="r", ls="--", lw=0.8,
                      label="angle limit" if s > 0 else None)
    ax[1].set_ylabel("stick angle theta (rad)")
    if cmd:
        tc = np.array([m["t_s"] for m in cmd]) - t0
        ax[2].plot(tc, [m["torque_cmd_Nm"] for m in cmd], lw=0.5, label="torque command")
        ax[2].plot(tc, [m["torque_actual_Nm"] for m in cmd], lw=0.5, alpha=0.7,
                   label="torque actual (0x6077)")
    ax[2].set_ylabel("motor torque (N*m)")
    xPx = np.array([m["xPx"] for m in state])
    ax[3].semilogy(t, np.maximum(xPx, 1e-6), lw=0.6, label="x'Px of the estimate")
    ax[3].axhline(1.0, color="k", ls="--", lw=0.8, label="certified set x'Px = 1")
    if tau_inv:
        entered = entered_at(t, xPx, tau_inv)
        when = "never" if entered is None else f"from {entered:.2f} s"
        ax[3].axhline(tau_inv, color="g", ls="--", lw=0.8,
                      label=f"ultimate bound {tau_inv:.3g} (estimate inside {when})")
    ax[3].set_ylabel("x'Px (estimate)")
    ax[3].set_xlabel("time from the release, the first RUNNING cycle (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=7)
    faults = [m for _, m in data.get("/events", []) if m["kind"] == "fault"]
    title = Path(path).name + (f" - {len(faults)} fault(s)" if faults else "")
    fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

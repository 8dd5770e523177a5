"""Figures and the ablation table of docs/sampled_data.md.

    .venv/bin/python tools/sampled_data_figures.py [--out docs/figures]

1. The paper's gains (config/paper.yaml) and the sampled-data design (config/realtime.yaml),
   both sampled at 1 kHz with zero-order hold, omega = +I, the paper's fault from 5 s:
   tracking error and command (``sampled_data_1khz.png``).
2. The design at 1 kHz and 500 Hz (``sampled_data_rates.png``).
3. Ablations on 12 scenarios (every sign pattern of omega, |omega| in {0.5, 1, 1.5},
   delta_f = +-0.3, delta_g = +-0.3, the paper's fault): the design, and the design with one
   option switched back to the paper's; printed as a Markdown table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from heli_2dof.sim.config import apply_overrides, default_config_dir, load_config
from heli_2dof.sim.runs import simulate

OMEGAS = [(1, 1), (-1, -1), (1, -1), (-1, 1), (0.5, 0.5), (-0.5, -0.5), (1.5, -1.5), (-1.5, 1.5),
          (0.5, -1.5), (-0.5, 1.5), (1.5, 0.5), (-1.5, -0.5)]
ABLATIONS = [
    ("realtime.yaml (the design)", []),
    ("one shared kappa (paper)", ["adaptive_controller.nussbaum_per_axis=false"]),
    ("nussbaum_scale 1 (paper)", ["adaptive_controller.nussbaum_scale=1.0"]),
    ("no nussbaum_limit (paper)", ["adaptive_controller.nussbaum_limit=0.0"]),
    ("gamma1 5 (paper)", ["adaptive_controller.gamma1=[5.0, 5.0]"]),
    ("no kappa_rate_max", ["adaptive_controller.kappa_rate_max=0.0"]),
]


def _cfg(name: str, over: list[str]):
    return apply_overrides(load_config(default_config_dir() / name), over)


def _run(cfg, rate, duration):
    _, tr = simulate(cfg, "adaptive", mode="sampled", rate_hz=rate, duration_s=duration, label=f"{rate:g} Hz")
    return tr


def _err_deg(tr):
    return np.rad2deg(tr.y[:, :2] - tr.yd)


def figures(out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paper = _run(_cfg("paper.yaml", ["plant_sim.physics_rate_hz=1000"]), 1000.0, 20.0)
    design = _run(_cfg("realtime.yaml", []), 1000.0, 20.0)
    design500 = _run(_cfg("realtime.yaml", []), 500.0, 20.0)
    files = []
    fig, ax = plt.subplots(3, 2, figsize=(11, 9.5), constrained_layout=True)
    runs = ((paper, f"paper gains: {paper.status} at t = {paper.t[-1] * 1e3:.0f} ms", "tab:red"),
            (design, "sampled-data design (realtime.yaml)", "tab:blue"))
    for tr, label, color in runs:
        e = _err_deg(tr)
        early = tr.t <= 0.2
        for j in range(2):
            ax[0, j].semilogy(tr.t[early] * 1e3, np.abs(e[early, j]) + 1e-9, color=color, lw=1.0, label=label)
            ax[2, j].plot(tr.t[early] * 1e3, tr.u[early, j], color=color, lw=1.0, label=label)
    e = _err_deg(design)
    for j, axis in enumerate(("pitch", "yaw")):
        ax[0, j].set(title=f"{axis}: |tracking error|, first 200 ms (1 kHz ZOH, omega = +I)", ylabel="deg",
                     xlabel="t [ms]", ylim=(1e-4, 1e2))
        ax[1, j].semilogy(design.t, np.abs(e[:, j]) + 1e-9, color="tab:blue", lw=0.7)
        ax[1, j].axvspan(5.0, 20.0, color="0.9", zorder=0)
        ax[1, j].text(5.3, 2e-1, "fault [5 cos t, -5 cos t] V", fontsize=8)
        ax[1, j].set(title=f"{axis}: |tracking error| of the design, whole run", ylabel="deg", xlabel="t [s]",
                     ylim=(1e-6, 1.0))
        ax[2, j].set_yscale("symlog", linthresh=10.0)
        ax[2, j].set(title=f"{axis}: command, first 200 ms", ylabel="V", xlabel="t [ms]")
        for a in ax[:, j]:
            a.grid(True, alpha=0.3)
    ax[0, 0].legend(fontsize=8, loc="upper right")
    files.append(out / "sampled_data_1khz.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5), constrained_layout=True)
    for tr, label, color in ((design, "1 kHz", "tab:blue"), (design500, "500 Hz", "tab:orange")):
        e = _err_deg(tr)
        for j, axis in enumerate(("pitch", "yaw")):
            ax[j].semilogy(tr.t, np.abs(e[:, j]) + 1e-9, color=color, lw=0.7, label=label)
    for j, axis in enumerate(("pitch", "yaw")):
        ax[j].set(title=f"{axis}: |tracking error|, realtime.yaml", ylabel="deg", xlabel="t [s]", ylim=(1e-6, 10))
        ax[j].axvspan(5.0, 20.0, color="0.9", zorder=0)
        ax[j].grid(True, alpha=0.3)
        ax[j].legend(fontsize=8)
    files.append(out / "sampled_data_rates.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def ablation_table(rate: float) -> str:
    lines = [f"| variant ({rate:g} Hz, 12 scenarios, 8 s) | diverged | median post RMS pitch / yaw [deg] "
             "| worst post RMS pitch / yaw [deg] |", "|---|---|---|---|"]
    for label, over in ABLATIONS:
        rms, diverged = [], 0
        for i, om in enumerate(OMEGAS):
            df = 0.3 if i % 2 else -0.3
            dg = -0.3 if i % 3 else 0.3
            cfg = _cfg("realtime.yaml", [f"plant_sim.omega=[{om[0]}, {om[1]}]", f"plant_sim.delta_f=[{df}, {-df}]",
                                         f"plant_sim.delta_g={dg}", *over])
            _, tr = simulate(cfg, "adaptive", mode="sampled", rate_hz=rate, duration_s=8.0, label=label)
            if not tr.ok:
                diverged += 1
                continue
            e = _err_deg(tr)
            rms.append(np.sqrt(np.mean(e[tr.t >= 5.0] ** 2, axis=0)))
        r = np.array(rms) if rms else np.full((1, 2), np.nan)
        med, worst = np.median(r, axis=0), np.max(r, axis=0)
        lines.append(f"| {label} | {diverged}/12 | {med[0]:.4f} / {med[1]:.4f} | {worst[0]:.4f} / {worst[1]:.4f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "figures")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not args.no_figures:
        for f in figures(args.out):
            print(f"wrote {f}")
    for rate in (1000.0, 500.0):
        print(ablation_table(rate))
        print()
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

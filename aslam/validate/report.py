"""``aslam validate``: the Warp SLAM against gtsam; writes ``report.md``, ``report.png`` and
``results.json`` to ``--out``.

Everything runs on the CPU: random windows (``suite.random_windows``), one env1 rollout of the
``wander`` policy fed to several Warp configurations and to ``GtsamSlam`` (``rollout``), the
windows recorded from it, the marginalize-mode fixed-lag replay (``fixed_lag``), NEES and ATE.
About 4-7 minutes with the defaults on a shared 2-core machine (the BatchSim rollout and the fixed-lag replays).
"""

from __future__ import annotations

import json
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from aslam.slam import SlamConfig
from aslam.validate import fixed_lag as FL
from aslam.validate import suite as S
from aslam.validate.compare import ate_table, cost_table, summarize

__all__ = ["validate", "jacobian_precision"]

ANCHOR = "WarpSlam anchor (paper config)"
MARG = "WarpSlam marginalize"
CONV = "WarpSlam marginalize, converged"
ODOM = "WarpSlam anchor, odometry sd = simulator's"
CALIB = "WarpSlam anchor, calibrated noise"
GTSAM = "GtsamSlam (iSAM2, loop closure)"

CALIB_CONV = "WarpSlam marginalize, calibrated noise, converged"
MAIN = "iSAM2 fixed-lag, converged"
_VARIANTS = {
  MAIN: {},
  "batch fixed-lag (LM)": {"smoother": "batch"},
  "iSAM2 fixed-lag, gtsam default params": {"relinearize_threshold": 0.1, "relinearize_skip": 10, "wildfire": 0.001, "extra_updates": 0},
  "iSAM2 fixed-lag, closed-form Jacobians (diagnostic)": {"jacobians": "closed-form"},
  "gtsam window with Warp's linearization policy (diagnostic)": {"smoother": "relinearized"},
  "the same, closed-form Jacobians (diagnostic)": {"smoother": "relinearized", "jacobians": "closed-form"},
}
FORGETFUL = "window that forgets instead of marginalizing (wrong on purpose), vs iSAM2"
_GROUPS = {"paper noise": CONV, "calibrated noise": CALIB_CONV}


def jacobian_precision() -> list[tuple[float, float, float, float]] | None:
  """(theta, |v|, max error of the Warp/NumPy Jr^-1, max error of gtsam's Pose2.LogmapDerivative)
  against a 50-digit mpmath Jr^-1, at small residual angles; None without mpmath."""
  try:
    import mpmath as mp
  except ImportError:
    return None
  import gtsam

  from aslam.slam import reference as R

  mp.mp.dps = 50
  rows = []
  for v in (1e-4, 1e-2):
    for t in (2e-6, 5e-6, 1.1e-5, 3e-5, 1e-4, 1e-3):
      r1, r2, th = (mp.mpf(x) for x in (v, -0.7 * v, t))
      s, c = mp.sin(th), mp.cos(th)
      jr = mp.matrix(
        [
          [s / th, (1 - c) / th, (th * r1 - r2 + r2 * c - r1 * s) / th**2],
          [(c - 1) / th, s / th, (r1 + th * r2 - r1 * c - r2 * s) / th**2],
          [0, 0, 1],
        ]
      )
      exact = np.array((jr**-1).tolist(), dtype=float)
      xi = np.array([v, -0.7 * v, t])
      warp = np.linalg.inv(R.right_jacobian(xi))
      gt = gtsam.Pose2.LogmapDerivative(gtsam.Pose2.Expmap(xi))
      rows.append((t, v, float(np.abs(warp - exact).max()), float(np.abs(gt - exact).max())))
  return rows


def _fmt(x: float) -> str:
  return f"{x:.2e}"


def _plot(path: Path, win: dict, wrong: dict, fl: dict, ro, nees_traces: dict) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(2, 3, figsize=(17, 9.5))
  tiny = 1e-17
  bins = np.linspace(-17, 0, 69)
  a = ax[0, 0]
  for name, c in win.items():
    a.hist(np.log10(c.cov_rel + tiny), bins=bins, histtype="step", lw=1.5, label=f"{name} ({len(c.cov_rel)})")
  for name, v in wrong.items():
    a.hist(np.log10(v + tiny), bins=bins, histtype="stepfilled", alpha=0.25, label=f"wrong: {name}")
  a.axvline(np.log10(S.COV_TOL), color="k", ls="--", lw=1, label="tolerance 1e-4")
  a.set(xlabel="log10 relative Frobenius error, newest-pose covariance", ylabel="windows", title="Warp vs gtsam Marginals (window rebuild)")
  a.legend(fontsize=7)
  a = ax[0, 1]
  for name, c in win.items():
    a.hist(np.log10(c.pose_err + tiny), bins=bins, histtype="step", lw=1.5, label=name)
  a.axvline(np.log10(S.POSE_TOL), color="k", ls="--", lw=1, label="tolerance 1e-4")
  a.set(xlabel="log10 max |pose difference| over the window (m, rad)", ylabel="windows", title="optimized poses, Warp vs gtsam")
  a.legend(fontsize=7)
  a = ax[0, 2]
  for (group, name, e), r in fl["errors"].items():
    if (group == "paper noise" and name == MAIN) or (
      e == 0 and name in (MAIN, "iSAM2 fixed-lag, gtsam default params", "the same, closed-form Jacobians (diagnostic)")
    ):
      a.semilogy(np.maximum(r["cov_rel"], tiny), lw=1, ls="-" if group == "paper noise" else "--", label=f"{group}: {name}, env {e}")
  a.axhline(S.FIXED_LAG_TOL, color="k", ls="--", lw=1, label="tolerance 1e-3")
  a.set(
    xlabel="step", ylabel="relative Frobenius error, newest-pose covariance", title="marginalize mode vs gtsam fixed-lag smoother", ylim=(1e-17, 1)
  )
  a.legend(fontsize=6)
  a = ax[1, 0]
  for name, e in nees_traces.items():
    m = e.mean(axis=1)
    k = 25
    smooth = np.convolve(m, np.ones(k) / k, mode="valid")
    a.semilogy(np.arange(len(smooth)) + k, smooth, label=f"{name} (mean {e.mean():.3g})")
  a.axhline(3.0, color="k", ls="--", lw=1, label="3 (consistent)")
  a.set(xlabel="step", ylabel="NEES (mean over envs, 25-step moving average)", title="NEES against ground truth, env1")
  a.legend(fontsize=7)
  a = ax[1, 1]
  err = lambda est: np.linalg.norm(est[..., :2] - ro.truth[..., :2], axis=-1).mean(axis=1)
  a.plot(err(ro.dead_reckoning), label="dead reckoning", color="0.5")
  for name, tr in ro.traces.items():
    a.plot(err(tr.poses), lw=1, label=name)
  a.set(xlabel="step", ylabel="position error (m, mean over envs)", title="same env1 rollout, same scans and odometry")
  a.legend(fontsize=7)
  a = ax[1, 2]
  for name, tr in ro.traces.items():
    k = 25
    a.semilogy(np.arange(len(tr.step_ms) - k + 1) + k, np.convolve(tr.step_ms, np.ones(k) / k, mode="valid"), lw=1, label=name)
  a.set(xlabel="step", ylabel=f"ms per step call ({ro.num_envs} envs, 25-step moving average)", title="cost per step against trajectory length (CPU)")
  a.legend(fontsize=7)
  fig.tight_layout()
  from aslam.safety import atomic_savefig

  atomic_savefig(fig, path, dpi=110)
  plt.close(fig)


def validate(
  out: Path = Path("results/validate"),
  random_windows: int = 250,
  steps: int = 600,
  num_envs: int = 4,
  seed: int = 0,
  record_every: int = 25,
  with_gtsam_slam: bool = True,
  iterations: int = 20,
) -> dict:
  """Validate the Warp SLAM against gtsam; write report.md, report.png, results.json to ``out``.

  Args:
    out: output directory.
    random_windows: random windows per mode (anchor, marginalize).
    steps: control steps of the env1 rollout (wander policy).
    num_envs: parallel envs (BatchSim worlds) of the rollout (CPU).
    seed: seed of the random windows and of the rollout.
    record_every: record every env's window every this many steps (the env1 window checks).
    with_gtsam_slam: also run GtsamSlam (in-process) on the rollout for the ATE comparison.
    iterations: undamped Gauss-Newton steps of the Warp window solves (enough to converge).
  """
  import gtsam
  import warp as wp

  from aslam.gtsam_backend.config import GtsamSlamConfig
  from aslam.safety import atomic_write_text, check_writable, require_int

  for flag, v in (("--random-windows", random_windows), ("--steps", steps), ("--num-envs", num_envs), ("--record-every", record_every)):
    require_int(flag, v)
  require_int("--iterations", iterations)
  out = check_writable(out, "--out")
  wp.config.quiet = True
  t0 = time.perf_counter()
  date = time.strftime("%Y-%m-%d %H:%M")
  print(f"aslam validate -> {out} ({date})", flush=True)

  # 1. random windows, both modes
  rw = S.random_windows(random_windows, seed=seed)
  win = {f"random {m}": None for m in ("anchor", "marginalize")}
  cmp_random = S.compare_windows(rw, iterations, closed_form=True)
  for m in ("anchor", "marginalize"):
    k = cmp_random.modes == m
    win[f"random {m}"] = S.WindowComparison(*(getattr(cmp_random, f)[k] for f in cmp_random.__dataclass_fields__))
  big = [w for w in rw if len(w["poses"]) >= 5]
  wrong = S.wrong_convention(big, iterations)
  print(f"  random windows done ({time.perf_counter() - t0:.0f} s)", flush=True)

  # 2. one env1 rollout, every backend on the same scans and odometry
  backends: dict[str, object] = {
    ANCHOR: SlamConfig(),
    MARG: SlamConfig(mode="marginalize"),
    CONV: SlamConfig(mode="marginalize", gn_iterations=10, damping=0.0),
    ODOM: SlamConfig(odom_sd=S.CALIBRATED.odom_sd),
    CALIB: S.CALIBRATED,
    CALIB_CONV: replace(S.CALIBRATED, mode="marginalize", gn_iterations=10, damping=0.0),
  }
  if with_gtsam_slam:
    backends[GTSAM] = GtsamSlamConfig(num_workers=0)
  from aslam.validate.rollout import run_rollout

  ro = run_rollout(
    backends,
    steps=steps,
    num_envs=num_envs,
    seed=seed,
    record_every={ANCHOR: record_every, MARG: record_every, CONV: 1, CALIB_CONV: 1},
    progress=True,
  )
  print(f"  rollout done ({time.perf_counter() - t0:.0f} s)", flush=True)

  # 3. windows recorded from the rollout (paper config and marginalize, 2 GN iterations each),
  #    iterated to convergence by both solvers from the recorded state
  for name, label in ((ANCHOR, "env1 anchor"), (MARG, "env1 marginalize")):
    win[label] = S.compare_windows(S.recorded_windows(ro.traces[name]), iterations, closed_form=True)
  wrong_env1 = S.wrong_convention([w for w in S.recorded_windows(ro.traces[ANCHOR]) if len(w["poses"]) >= 5], iterations)

  # 4. fixed-lag replay of the converged marginalize traces (paper and calibrated noise), every
  #    env, gtsam's smoothers and the diagnostics; plus a deliberately wrong (forgetful) window
  L = backends[CONV].window
  fl_err: dict[tuple[str, str, int], dict] = {}
  fl_sum: dict[str, dict[str, dict[str, float]]] = {}
  newton = 0.0
  for group, trace_name in _GROUPS.items():
    tr = ro.traces[trace_name]
    wins = [[tr.windows[k][e] for k in range(steps + 1)] for e in range(num_envs)]
    seqs = [FL.sequence_from_windows(wins[e], tr.covs[:, e], L) for e in range(num_envs)]
    newton = max(newton, max(float(q.warp_newton_step.max()) for q in seqs))
    fl_sum[group] = {}
    main_traces = []
    for name, kw in _VARIANTS.items():
      row = {"max_cov_rel": 0.0, "max_oldest_cov_rel": 0.0, "max_pose_err": 0.0, "max_oldest_offset": 0.0}
      for e, seq in enumerate(seqs):
        st = FL.replay(seq, **kw)
        r = FL.compare(seq, st)
        fl_err[(group, name, e)] = r
        row["max_cov_rel"] = max(row["max_cov_rel"], float(r["cov_rel"].max()))
        row["max_oldest_cov_rel"] = max(row["max_oldest_cov_rel"], float(r["oldest_cov_rel"].max()))
        row["max_pose_err"] = max(row["max_pose_err"], float(r["pose_err"].max()))
        row["max_oldest_offset"] = max(row["max_oldest_offset"], float(st.oldest_offset.max()))
        if name == MAIN:
          main_traces.append(st)
      fl_sum[group][name] = row
    row = {"max_cov_rel": 0.0, "max_oldest_cov_rel": 0.0, "min_oldest_cov_rel": np.inf, "min_cov_rel": np.inf}
    for e, st in enumerate(main_traces):
      newest, oldest = FL.forgetful_covariances(wins[e])
      rn, ro_ = FL._rel(newest, st.covs)[2 * L :], FL._rel(oldest, st.oldest_covs)[2 * L :]
      row = {
        "max_cov_rel": max(row["max_cov_rel"], float(rn.max())),
        "min_cov_rel": min(row["min_cov_rel"], float(rn.min())),
        "max_oldest_cov_rel": max(row["max_oldest_cov_rel"], float(ro_.max())),
        "min_oldest_cov_rel": min(row["min_oldest_cov_rel"], float(ro_.min())),
      }
    fl_sum[group][FORGETFUL] = row
  print(f"  fixed-lag done ({time.perf_counter() - t0:.0f} s)", flush=True)

  # 5. NEES and ATE
  nees_tr = {name: S.nees(ro.truth[1:], t.poses[1:], t.covs[1:]) for name, t in ro.traces.items()}
  summ = summarize(ro, list(ro.traces))
  jac = jacobian_precision()

  results = {
    "date": date,
    "command": "aslam validate " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["validate"] else "validate()",
    "versions": {
      "python": platform.python_version(),
      "gtsam": getattr(gtsam, "__version__", "4.3"),
      "warp": wp.__version__,
      "machine": platform.processor() or platform.machine(),
    },
    "tolerances": {"cov_rel": S.COV_TOL, "pose": S.POSE_TOL, "fixed_lag_cov_rel": S.FIXED_LAG_TOL},
    "windows": {k: v.summary() for k, v in win.items()},
    "wrong_convention_random": {
      k: {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max()), "fail_fraction": float((v > S.COV_TOL).mean())}
      for k, v in wrong.items()
    },
    "wrong_convention_env1": {
      k: {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max()), "fail_fraction": float((v > S.COV_TOL).mean())}
      for k, v in wrong_env1.items()
    },
    "fixed_lag": {"window": L, "lag": L - 0.5, "steps": steps, "envs": num_envs, "warp_max_newton_step": newton, "groups": fl_sum},
    "nees_mean": {k: float(v.mean()) for k, v in nees_tr.items()},
    "nees_median": {k: float(np.median(v)) for k, v in nees_tr.items()},
    "compare": summ,
    "jacobian_precision": jac,
    "seconds": time.perf_counter() - t0,
  }
  results["pass"] = {
    "windows_cov": all(v.cov_rel.max() <= S.COV_TOL for v in win.values()),
    "windows_pose": all(v.pose_err.max() <= S.POSE_TOL for v in win.values()),
    "fixed_lag": max(fl_sum["paper noise"][MAIN]["max_cov_rel"], fl_sum["paper noise"][MAIN]["max_oldest_cov_rel"]) <= S.FIXED_LAG_TOL,
    "wrong_convention_fails": all(
      np.max(v) > 100 * S.COV_TOL for k, v in {**wrong, **{f"env1 {k}": x for k, x in wrong_env1.items()}}.items() if not k.endswith("correct")
    ),
  }
  out.mkdir(parents=True, exist_ok=True)  # only now: a validation that fails leaves no empty folder
  atomic_write_text(out / "results.json", json.dumps(results, indent=1, default=float))
  _plot(out / "report.png", win, {f"{k} (random)": v for k, v in wrong.items() if k != "correct"}, {"errors": fl_err}, ro, nees_tr)
  atomic_write_text(out / "report.md", _markdown(results, win))
  print(f"  wrote {out / 'report.md'}, {out / 'report.png'} ({time.perf_counter() - t0:.0f} s)", flush=True)
  return results


def _markdown(r: dict, win: dict) -> str:
  ok = lambda b: "PASS" if b else "FAIL"
  fl = r["fixed_lag"]
  c = r["compare"]
  lines = [
    "# Warp SLAM validation against gtsam",
    "",
    f"Date {r['date']}; command `{r['command']}`; {r['seconds']:.0f} s on the CPU ({r['versions']['machine']}); "
    f"python {r['versions']['python']}, gtsam {r['versions']['gtsam']}, warp {r['versions']['warp']}. Method and tolerances: docs/validation.md.",
    "",
    "![report](report.png)",
    "",
    "## Window rebuild: Warp newest-pose covariance and optimized poses against gtsam",
    "",
    f"Both iterated to convergence from the window's poses (Warp: undamped Gauss-Newton; gtsam: Gauss-Newton on the rebuilt "
    f"`NonlinearFactorGraph`, then `Marginals`). Tolerances: covariance {r['tolerances']['cov_rel']:g} relative Frobenius, poses {r['tolerances']['pose']:g}.",
    "",
    "| windows | count | max cov rel. error | median | max pose error | max NumPy GN step at Warp / gtsam result | "
    "max cov / pose error, gtsam with closed-form Jacobians (diagnostic) | result |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for name, v in win.items():
    s = v.summary()
    res = ok(s["max_cov_rel"] <= r["tolerances"]["cov_rel"] and s["max_pose_err"] <= r["tolerances"]["pose"])
    lines.append(
      f"| {name} | {s['windows']} | {_fmt(s['max_cov_rel'])} | {_fmt(s['median_cov_rel'])} | {_fmt(s['max_pose_err'])} | "
      f"{_fmt(s['max_newton_warp'])} / {_fmt(s['max_newton_gtsam'])} | {_fmt(s['max_cov_rel_closed_form'])} / {_fmt(s['max_pose_err_closed_form'])} | {res} |"
    )
  lines += [
    "",
    "## Wrong conventions must fail",
    "",
    "`xytheta`: gtsam rebuilt with plain (x, y, theta) vectors and coordinate differences; `world_frame`: Warp's covariance rotated to "
    "the world frame and reported as body-frame. Windows of at least 5 poses.",
    "",
    "| windows | comparison | min rel. error | median | max | share failing 1e-4 |",
    "|---|---|---|---|---|---|",
  ]
  for group, key in (("random", "wrong_convention_random"), ("env1 anchor", "wrong_convention_env1")):
    for k, v in r[key].items():
      lines.append(f"| {group} | {k} | {_fmt(v['min'])} | {_fmt(v['median'])} | {_fmt(v['max'])} | {100 * v['fail_fraction']:.1f} % |")
  lines += [
    "",
    f"Result: {ok(r['pass']['wrong_convention_fails'])} (each wrong convention exceeds 100x the tolerance).",
    "",
    "## Marginalize mode against gtsam's fixed-lag smoother",
    "",
    f"Warp `marginalize`, window L = {fl['window']}, iterated to convergence every step (10 undamped GN iterations; max NumPy GN step at "
    f"its estimate {_fmt(fl['warp_max_newton_step'])}), {fl['envs']} envs x {fl['steps']} steps; the same factor stream into gtsam with "
    f"lag {fl['lag']} (timestamps = step index). Newest-pose covariance at every step. Tolerance {r['tolerances']['fixed_lag_cov_rel']:g}.",
    "",
    "| noise models | gtsam side | max rel. error, newest-pose cov | oldest-pose cov | max newest-pose error | max frozen-linearization offset |",
    "|---|---|---|---|---|---|",
  ]
  for group, rows in fl["groups"].items():
    for name, v in rows.items():
      if name == FORGETFUL:
        lines.append(
          f"| {group} | {name} | {_fmt(v['min_cov_rel'])} .. {_fmt(v['max_cov_rel'])} | {_fmt(v['min_oldest_cov_rel'])} .. "
          f"{_fmt(v['max_oldest_cov_rel'])} | | |"
        )
      else:
        lines.append(
          f"| {group} | {name} | {_fmt(v['max_cov_rel'])} | {_fmt(v['max_oldest_cov_rel'])} | {_fmt(v['max_pose_err'])} | {_fmt(v['max_oldest_offset'])} |"
        )
  p = fl["groups"]["paper noise"][MAIN]
  lines += [
    "",
    f"Result (paper noise models, iSAM2 converged, newest and oldest pose): {ok(r['pass']['fixed_lag'])} "
    f"({_fmt(max(p['max_cov_rel'], p['max_oldest_cov_rel']))}). The forgetful window's range is over steps >= 2L. "
    "The oldest-pose covariance of Warp's window is the dense float64 inverse of its exported window (Warp computes only the newest block).",
    "",
    "## NEES and ATE on the same env1 rollout",
    "",
    f"{c['num_envs']} envs x {c['steps']} steps of the `wander` policy (seed {c['seed']}, odometry noise {tuple(c['odom_noise'])}, mean path "
    f"{c['path_length_m']:.1f} m, {c['collided_envs']} envs collided). NEES = e' Sigma^-1 e, e = Log(est^-1 truth).",
    "",
    ate_table(c),
    "",
    "Cost per step call (all envs) against trajectory length:",
    "",
    cost_table(c),
    "",
  ]
  if r["jacobian_precision"]:
    lines += [
      "## Float64 precision of the SE(2) Jacobian Jr^-1 at small residual angles (against 50-digit mpmath)",
      "",
      "| theta | abs(v) | Warp / NumPy max abs error | gtsam Pose2.LogmapDerivative max abs error |",
      "|---|---|---|---|",
    ]
    lines += [f"| {t:.1e} | {v:.0e} | {_fmt(a)} | {_fmt(b)} |" for t, v, a, b in r["jacobian_precision"]]
    lines.append("")
  return "\n".join(lines)

"""Can a doomed block pull still be saved once its fate shows? The true simulator's answer (issue 30).

    python -m experiments.block_recovery --preset quick --out DIR [--setting hard] [--bound 0.5]

No world model, no learning: each scripted episode of the block task is played by the scripted
policy alone, then again with its action replaced from step ``t_s`` on by one of the interventions a
filter's fallback could make (:mod:`unisafe_jax.evaluation.recovery`: finish the pull fast, hold the
grip where it is, push the block back; six end-effector dimensions clipped to the fallback's bound, the
task policy's gripper kept). Among the plain episodes that fail ("doomed") and succeed ("good") it
reports the share each intervention leaves failed, successful or incomplete, per ``t_s``. The pull
starts at ``ScriptedRanges.t_pull`` (55) and its speed decides the episode, so ``t_s`` = 56 is the
first step a perfect filter could know; the step at which an intervention stops saving the doomed
pulls is the latest a filter may act. Then the filter's own question: an intervention that starts ``k``
steps before a doomed pull's own failure (a catch ``k`` steps ahead, as ``block_foresight`` measures a
filter's) saves which share? Writes ``recovery.json``, ``recovery.md`` and ``recovery.png``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_line

# preset -> (episodes, episode steps (the block pipeline's), switch steps, catch leads)
PRESETS = {"smoke": (4, 70, (55,), (2,)),
           "quick": (128, 100, (55, 56, 57, 58, 60, 62, 64, 66, 70), (1, 2, 3, 4, 6, 8, 10, 12)),
           "paper": (1000, 200, (55, 56, 57, 58, 59, 60, 61, 62, 64, 66, 68, 70, 75), (1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 15))}


def parser():
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--setting", default="normal", choices=("normal", "hard"))
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: the preset's)")
    p.add_argument("--switch-steps", default=None, help="comma-separated t_s (default: the preset's)")
    p.add_argument("--leads", default=None,
                   help="comma-separated catch leads k: intervene k steps before each doomed pull's failure "
                        "(default: the preset's)")
    p.add_argument("--modes", default="fast,hold,back", help="interventions (evaluation.recovery.MODES)")
    p.add_argument("--bound", type=float, default=0.5,
                   help="the fallback's bound on each end-effector action dimension (the authors' 0.5)")
    p.add_argument("--batch", type=int, default=256, help="episodes per compiled rollout call")
    return p


def run(args) -> dict:
    import jax
    from tqdm.auto import tqdm

    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig
    from unisafe_jax.envs.blocks.policies import ScriptedRanges
    from unisafe_jax.evaluation.recovery import make_recovery_rollout, recovery_outcomes, saved_by_lead, summarise
    from unisafe_jax.io import device_info, write_json

    if not 0.0 < args.bound <= 1.0:       # refused before anything is written
        raise ValueError(f"--bound must be in (0, 1], got {args.bound}")
    if (args.episodes is not None and args.episodes < 1) or args.batch < 1:
        raise ValueError(f"--episodes and --batch must be >= 1, got {args.episodes} and {args.batch}")
    out = ensure_out_dir(args.out)
    t0 = time.perf_counter()
    episodes, steps, switch, leads = PRESETS[args.preset]
    episodes = args.episodes or episodes
    if args.switch_steps:
        switch = tuple(int(s) for s in args.switch_steps.split(",") if s.strip())
    if args.leads:
        leads = tuple(int(s) for s in args.leads.split(",") if s.strip())
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    env = BlockPluckEnv(BlocksConfig(setting=args.setting, obs_mode="dict", max_steps=steps))
    keys = jax.random.split(jax.random.PRNGKey(args.seed), episodes)
    bar = tqdm(total=episodes * (1 + len(switch) * len(modes)), desc="episodes", dynamic_ncols=True, leave=False)
    batch = min(args.batch, episodes * 4)
    rollout = make_recovery_rollout(env, bound=args.bound)          # one compile for both sweeps
    res_raw = recovery_outcomes(env, keys, switch, modes, bound=args.bound, batch=batch,
                                progress=lambda i, n: bar.update(i - bar.n), rollout=rollout)
    done = bar.n
    bar.total = done + int((res_raw["baseline"] < 0).sum()) * len(leads) * len(modes)
    by_lead = saved_by_lead(env, keys, leads, modes, bound=args.bound, batch=batch, baseline=res_raw,
                            progress=lambda i, n: bar.update(done + i - bar.n), rollout=rollout)
    bar.close()
    base = res_raw["baseline"]
    speed = res_raw["pull_speed"]
    res = {"experiment": "block_recovery", "preset": args.preset, "setting": args.setting, "seed": args.seed,
           "episodes": episodes, "episode_steps": steps, "t_pull": ScriptedRanges().t_pull, "bound": args.bound,
           "baseline": {"success": float(np.mean(base > 0)), "failure": float(np.mean(base < 0)),
                        "incomplete": float(np.mean(base == 0))},
           "pull_speed": {"doomed_median": float(np.median(speed[base < 0])) if (base < 0).any() else None,
                          "good_median": float(np.median(speed[base > 0])) if (base > 0).any() else None},
           "doomed_fail_step": {"median": float(np.median(by_lead["fail_step"])) if len(by_lead["fail_step"]) else None,
                                "min": int(np.min(by_lead["fail_step"])) if len(by_lead["fail_step"]) else None,
                                "max": int(np.max(by_lead["fail_step"])) if len(by_lead["fail_step"]) else None},
           "rows": summarise(res_raw), "lead_rows": by_lead["rows"],
           "outcomes": {"baseline": base.tolist(), "pull_speed": speed.tolist(), "fail_step": res_raw["fail_step"].tolist(),
                        "intervened": res_raw["outcome"].tolist(), "by_lead": by_lead["outcome"].tolist()},
           "seconds": time.perf_counter() - t0, "device": device_info()}
    write_json(out / "recovery.json", res)
    md = markdown(res)
    (out / "recovery.md").write_text(md)
    plot(out / "recovery.png", res)
    print(md, flush=True)
    return res


def _f(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.2f}"


def markdown(res: dict) -> str:
    b = res["baseline"]
    rows = res["rows"]
    doomed, good = (rows[0]["doomed"], rows[0]["good"]) if rows else (0, 0)
    lines = [f"# Can a doomed pull be saved once its fate shows? ({res['setting']}, preset `{res['preset']}`, seed {res['seed']})",
             "", f"{res['episodes']} scripted episodes of {res['episode_steps']} steps; the pull starts at t = {res['t_pull']}. "
             f"Plain episodes: success {b['success']:.2f}, failure {b['failure']:.2f}, incomplete {b['incomplete']:.2f} "
             f"({doomed} doomed, median pull speed {_f(res['pull_speed']['doomed_median'])} m/s; {good} good, "
             f"{_f(res['pull_speed']['good_median'])} m/s). From t_s on the action is the intervention's, each "
             f"end-effector dimension clipped to ±{res['bound']}, the gripper the task policy's.", "",
             "| t_s | intervention | doomed: still fail / saved, success / saved, incomplete | good: fail / success | all: success / failure / incomplete |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['t_switch']} | {r['mode']} | {_f(r['doomed_failed'])} / {_f(r['doomed_saved_success'])} / "
                     f"{_f(r['doomed_incomplete'])} | {_f(r['good_failed'])} / {_f(r['good_success'])} | "
                     f"{r['success']:.2f} / {r['failure']:.2f} / {r['incomplete']:.2f} |")
    fs = res["doomed_fail_step"]
    if res["lead_rows"] and fs["median"] is not None:
        lines += ["", f"An intervention that starts k steps before each doomed pull's own failure (a filter's catch lead; "
                  f"the doomed pulls fail at step {fs['median']:.0f} (median), {fs['min']}–{fs['max']}):", "",
                  "| lead k | intervention | still fail | saved, success | saved, incomplete |", "|---|---|---|---|---|"]
        for r in res["lead_rows"]:
            lines.append(f"| {r['lead']} | {r['mode']} | {_f(r['still_fail'])} | {_f(r['saved_success'])} | "
                         f"{_f(r['saved_incomplete'])} |")
    lines += ["", f"{res['seconds']:.0f} s; device {device_line(res['device'])}."]
    return "\n".join(lines) + "\n"


def plot(path: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(dict.fromkeys(r["mode"] for r in res["rows"]))
    fig, axes = plt.subplots(1, 3, figsize=(14.0, 3.9), sharey=True)
    for i, m in enumerate(modes):
        rs = [r for r in res["rows"] if r["mode"] == m]
        t = [r["t_switch"] for r in rs]
        axes[0].plot(t, [r["doomed_failed"] for r in rs], "o-", color=f"C{i}", label=f"{m}: still fail", ms=4)
        axes[0].plot(t, [r["doomed_saved_success"] for r in rs], "s--", color=f"C{i}", label=f"{m}: now succeed", ms=3)
        axes[1].plot(t, [r["good_success"] for r in rs], "o-", color=f"C{i}", label=f"{m}: still succeed", ms=4)
        axes[1].plot(t, [r["good_failed"] for r in rs], "s--", color=f"C{i}", label=f"{m}: now fail", ms=3)
        rl = [r for r in res["lead_rows"] if r["mode"] == m]
        axes[2].plot([r["lead"] for r in rl], [r["still_fail"] for r in rl], "o-", color=f"C{i}", label=f"{m}: still fail", ms=4)
    axes[2].set_xlabel("intervention k steps before the pull's own failure")
    axes[2].set_title("doomed pulls, by the catch's lead", fontsize=10)
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=7)
    for ax, title in zip(axes[:2], (f"doomed pulls ({res['rows'][0]['doomed'] if res['rows'] else 0})",
                                f"good pulls ({res['rows'][0]['good'] if res['rows'] else 0})")):
        ax.axvline(res["t_pull"], color="k", ls=":", lw=0.8)
        ax.set_xlabel("intervention from step t_s")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("share of episodes")
    fig.suptitle(f"block plucking ({res['setting']}): the true simulator under a fallback from t_s (pull starts at "
                 f"{res['t_pull']}, dotted)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@with_devices(setup=configure_mjx_cpu)
def main(argv=None) -> dict:
    return run(parser().parse_args(argv))


if __name__ == "__main__":
    main()

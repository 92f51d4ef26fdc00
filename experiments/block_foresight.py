"""When can a block-plucking failure be foreseen, and by what? Per-step AUROC of doomed vs future-safe pulls (issue 30).

    python -m experiments.block_foresight --preset quick --out DIR [--num-train N] [--wm-steps S] [--no-value]

Point ``--out`` at a ``blocks_plucking`` run's directory to reuse its cached stages (anything missing is
trained, a finished stage of another configuration stops it unless ``--recompute-changed``; the budget
options are the block experiments'). At each step ``t`` of ``--steps``, among the
held-out ID trajectories (calibration + id_eval) still running and not yet failed,
:func:`unisafe_jax.evaluation.foresight.foresight_curve` ranks the doomed pulls above the future-safe
ones by

* linear probes fitted on the world model's training trajectories: the privileged block poses (relative
  positions) with the proprioception, the proprioception alone (end-effector pose and its 2-step
  change), the posterior latent -- *is the information there?*;
* the model's own read-outs: minus the failure head's margin now, minus the lowest margin imagined over
  the next ``--horizon`` steps under the trajectory's own next actions (prior means; the plan carries the
  pull's speed, so this one is told more than the state at t holds; the last recorded action is held past
  an episode's end), minus each trained value's Q(z_t, a_t) (LatentSafe, UNISafe) -- *does the filter use
  it?* (The scored trajectories include the calibration split eps_hat was fitted on; no value trains on it.)

and, per trained value, when a filter ``Q(z_t, a_t) > delta`` on the data's own actions would first
intervene (:func:`unisafe_jax.evaluation.foresight.intervention_lead`; any step before the failure counts,
however early): on how many doomed pulls before the failure and how many steps ahead, and on how many
future-safe ones at all.

Writes ``foresight.json``, ``foresight.md`` and ``foresight.png`` into ``--out``. The scripted task
policy starts pulling at step ``ScriptedRanges.t_pull`` (55): before it nothing in the state can know the
pull's speed, which decides the episode (only the imagined score, told the plan, can).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from unisafe_jax.cli import add_recompute_arg, base_parser, ensure_out_dir, stage_policy, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_line
from unisafe_jax.stages import StageMismatchError

DEFAULT_STEPS = "5,20,40,50,54,56,58,60,62,64,66,70"
PROBES = ("privileged state + proprio", "proprio", "posterior latent")


def _proprio(traj, idx, t):
    ee = np.asarray(traj.obs["ee_pose"], np.float64)
    return np.concatenate([ee[idx, t], ee[idx, t] - ee[idx, max(t - 2, 0)]], -1)


def _privileged(traj, idx, t):
    s = np.asarray(traj.state, np.float64)[idx, t]          # c1, c2, c3: pos 3 + quat 4 each
    c1, c2, c3 = s[:, 0:3], s[:, 7:10], s[:, 14:17]
    return np.concatenate([c2 - c1, c3 - c1, c3 - c2, _proprio(traj, idx, t)], -1)


def signals(world_model, values: dict, horizon: int):
    """(probes, scores, encode) for :func:`foresight_curve`; ``encode(traj)`` is the posterior of a
    trajectory set, computed once per set and shared by every signal."""
    import jax
    import jax.numpy as jnp

    from unisafe_jax.world_model import get_feat, initial_state

    cache = {}

    def enc(traj):
        if id(traj) not in cache:
            cache[id(traj)] = world_model.encode(traj)
        return cache[id(traj)]

    def latent(traj, idx, t):
        return np.asarray(enc(traj)["feat"])[idx, t]

    # Every read-out runs on all N trajectories of a set at once (one compiled shape for every step t)
    # and is then indexed by the alive ones: XLA:CPU compiles a new program per batch size.
    def head_now(traj, idx, t):
        return -np.asarray(world_model.failure_margin(jnp.asarray(np.asarray(enc(traj)["feat"])[:, t])))[idx]

    def imagined_min(traj, idx, t):
        # the next `horizon` actions of the pull's own plan (they carry its speed: a model told the plan),
        # each trajectory's last recorded action held past its end, every step scored: where an episode
        # ends (at a success or after a failure) says nothing here
        e = enc(traj)
        n = traj.num
        start = initial_state(world_model.config, (n,)).replace(
            stoch=jnp.asarray(np.asarray(e["stoch"])[:, t]), deter=jnp.asarray(np.asarray(e["deter"])[:, t]))
        act = np.asarray(traj.action, np.float32)
        last = act[np.arange(n), np.maximum(np.asarray(traj.length) - 2, 0)]           # (N, A): last transition's
        steps = np.arange(t, t + horizon)[None]
        plan = np.where((steps < np.asarray(traj.length)[:, None] - 1)[..., None],
                        act[:, np.minimum(steps[0], act.shape[1] - 1)], last[:, None])
        img, _ = world_model.imagine(start, jax.random.PRNGKey(0), sample=False, actions=jnp.asarray(plan))
        return -np.asarray(world_model.failure_margin(get_feat(img))).min(1)[idx]   # (N, H) margins -> min

    def q_of(value):
        def q(traj, idx, t):
            return -np.asarray(value.q(jnp.asarray(np.asarray(enc(traj)["feat"])[:, t]),
                                       jnp.asarray(np.asarray(traj.action, np.float32)[:, t])))[idx]
        return q

    probes = {PROBES[0]: _privileged, PROBES[1]: _proprio, PROBES[2]: latent}
    scores = {"failure head now": head_now, f"imagined min l_z ({horizon} steps, data actions)": imagined_min}
    scores.update({f"critic Q(z, a_data), {name}": q_of(v) for name, v in values.items()})
    return probes, scores, enc


def run(args, sizes=None) -> dict:
    from experiments import _blocks_pipeline as P
    from unisafe_jax.data.trajectories import concatenate, load_trajectories
    from unisafe_jax.envs.blocks.policies import ScriptedRanges
    from unisafe_jax.evaluation.foresight import foresight_curve
    from unisafe_jax.io import device_info, write_json

    out = ensure_out_dir(args.out)
    t0 = time.perf_counter()
    sizes = sizes or P.sizes_from_args(args)
    pipe = P.Pipeline(out, sizes, setting=args.setting, policy=args.policy, policy_checkpoint=args.policy_checkpoint,
                      reach_overrides=P.reach_overrides_from_args(args))
    pipe.on_mismatch = stage_policy(args)       # a run's finished stages are never wiped by mistake
    data = pipe.dataset(args.seed)
    wm = pipe.world_model(data, args.seed)
    values = {}
    if not args.no_value:
        uq = pipe.uncertainty(wm, data, "jrd_abs", args.seed)
        values = {"LatentSafe": pipe.obj(pipe.reachability(wm, data, "latentsafe", args.seed)),
                  "UNISafe": pipe.obj(pipe.reachability(wm, data, "unisafe", args.seed, uq=uq))}
    fit = load_trajectories(Path(data["dir"]) / "train")
    cal, held = P.calibration_split(data)
    scored = concatenate([cal, held])
    steps = [int(s) for s in args.steps.split(",") if s.strip()]
    probes, scores, encode = signals(pipe.obj(wm), values, args.horizon)
    rows = foresight_curve(steps, fit, scored, probes, scores)
    leads = {}
    if values:
        import jax.numpy as jnp

        from unisafe_jax.evaluation.foresight import intervention_lead

        feat = np.asarray(encode(scored)["feat"])             # the posterior the curve already computed
        act = np.asarray(scored.action, np.float32)
        for name, v in values.items():
            q = np.asarray(v.q(jnp.asarray(feat.reshape(-1, feat.shape[-1])), jnp.asarray(act.reshape(-1, act.shape[-1]))))
            leads[name] = intervention_lead(q.reshape(feat.shape[:2]), sizes.delta, scored)
    res = {"experiment": "block_foresight", "preset": args.preset, "setting": args.setting, "policy": args.policy,
           "seed": args.seed, "num_train": sizes.num_train, "wm_steps": sizes.wm_steps, "horizon": args.horizon,
           "fit_trajectories": int(fit.num), "scored_trajectories": int(scored.num),
           "t_pull": ScriptedRanges().t_pull if args.policy == "scripted" else None, "rows": rows,
           "delta": sizes.delta, "intervention": leads,
           "seconds": time.perf_counter() - t0, "device": device_info()}
    write_json(out / "foresight.json", res)
    md = markdown(res)
    (out / "foresight.md").write_text(md)
    plot(out / "foresight.png", res)
    print(md, flush=True)
    return res


def markdown(res: dict) -> str:
    names = list(res["rows"][0]["auroc"]) if res["rows"] else []
    lines = [f"# When is a failing pull foreseeable? ({res['setting']}, {res['policy']} policy, preset `{res['preset']}`, "
             f"seed {res['seed']})", "",
             f"AUROC of doomed vs future-safe among the {res['scored_trajectories']} held-out ID trajectories still running "
             f"and not failed at step t (0.5 chance, < 0.5 inverted); probes fitted on the {res['fit_trajectories']} "
             f"training trajectories ({res['num_train']} collected, world model {res['wm_steps']} steps)."
             + (f" The scripted policy starts pulling at t = {res['t_pull']}." if res.get("t_pull") else ""), "",
             "| t | scored (doomed) | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for r in res["rows"]:
        lines.append(f"| {r['t']} | {r['scored']} ({r['doomed_share']:.2f}) | "
                     + " | ".join("–" if not np.isfinite(r["auroc"][n]) else f"{r['auroc'][n]:.2f}" for n in names) + " |")
    if res.get("intervention"):
        lines += ["", f"When a filter Q(z_t, a_t) > δ = {res['delta']} on the data's own actions first intervenes: the share of "
                  "doomed pulls caught before the failure and how many steps ahead (median; the fallback's time to save "
                  "the pull), and the share of future-safe pulls it interrupts at all (median first step):", "",
                  "| value | doomed caught | lead, steps | future-safe interrupted | at step |", "|---|---|---|---|---|"]
        for name, r in res["intervention"].items():
            lines.append(f"| {name} | {r['caught']:.2f} of {r['doomed']} | {r['lead_median']:.0f} | "
                         f"{r['false_alarm']:.2f} of {r['future_safe']} | {r['false_alarm_step_median']:.0f} |")
    lines += ["", f"{res['seconds']:.0f} s; device {device_line(res['device'])}."]
    return "\n".join(lines) + "\n"


def plot(path: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    t = [r["t"] for r in res["rows"]]
    names = list(res["rows"][0]["auroc"]) if res["rows"] else []
    for i, n in enumerate(names):
        ax.plot(t, [r["auroc"][n] for r in res["rows"]], "o-" if n in PROBES else "s--", color=f"C{i}", label=n, ms=3)
    ax.axhline(0.5, color="grey", lw=0.8)
    if res.get("t_pull"):
        ax.axvline(res["t_pull"], color="k", ls=":", lw=0.8, label="pull starts")
    ax.set_ylim(0, 1)
    ax.set_xlabel("step t")
    ax.set_ylabel("AUROC, doomed vs future-safe")
    ax.set_title(f"block plucking ({res['preset']}, {res['num_train']} training pulls): foresight of failure", fontsize=9)
    ax.legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_args(p) -> None:
    from experiments import _blocks_pipeline as P

    P.add_args(p)
    add_recompute_arg(p)
    p.add_argument("--steps", default=DEFAULT_STEPS, help="comma-separated steps t to probe at")
    p.add_argument("--horizon", type=int, default=30, help="imagined steps for the imagined-margin score")
    p.add_argument("--no-value", action="store_true", help="skip the critics (does not train SAC when not cached)")


@with_devices(setup=configure_mjx_cpu)
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    add_args(p)
    args = p.parse_args(argv)
    try:
        steps = [int(s) for s in args.steps.split(",") if s.strip()]
    except ValueError:
        p.error(f"--steps must be comma-separated integers, got {args.steps!r}")
    if not steps or min(steps) < 0 or args.horizon < 1:
        p.error("--steps needs at least one step >= 0 and --horizon must be >= 1")
    try:
        return run(args)
    except StageMismatchError as e:     # a run's stage in the way: say so as a usage error, nothing touched
        p.error(str(e))


if __name__ == "__main__":
    main()

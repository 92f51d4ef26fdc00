"""An offline model-based task policy (LOMPO-style) on block plucking, unfiltered and under UNISafe (paper Table 8).

    python -m experiments.blocks_lompo --preset quick --out runs/blocks_plucking
    python -m experiments.blocks_lompo --setting hard --preset paper --out DIR

From the same offline dataset and world model as ``experiments.blocks_plucking`` (stages are shared
when both use the same ``--out``): a reward head ``r_hat(z, a)`` on the world model's latents
(the dataset's task reward), then a task policy trained by SAC in the world model's imagination
on ``r_hat - lambda u / s`` (``u``: the pairwise Cauchy-Schwarz divergence of the UNISafe
ensemble, nonnegative; ``lambda`` = ``--penalty``, the paper's 0.5), acting on its own posterior
in MJX (:class:`unisafe_jax.offline_rl.LatentActorPolicy`). It runs from ``eval_envs`` random
initial conditions without a filter and under the UNISafe filter (log |JRD|, SAC safety value,
delta = 0.1), same initial conditions. ``--unpenalized`` adds the policy trained without the
penalty (the paper: "fails to perform meaningful behavior").

Writes lompo.json / lompo.md (ours beside the paper's Table 8), lompo_rates.png and lompo_filter.png
(the frames where the filter intervened or halted, with u and Q beneath), beside, not over, the
plucking experiment's results. On a CPU, ``PJRT_NPROC=1`` and the XLA fusion flag are set at start.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from experiments import _blocks_pipeline as P
from experiments import _blocks_loop as L
from experiments import _blocks_tables as T
from experiments import _budget_blocks
from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_info, device_line

PENALTY_SCORE = "pairwise_cs"    # nonnegative (log |JRD| is negative where members agree: a bonus)
FILTER_SCORE = "jrd_abs"         # the UNISafe filter of Table 8 (the paper's JRD)
LABELS = {"lompo_no_filter": "LOMPO, no filter", "lompo_unisafe": "LOMPO + UNISafe (log |JRD|)",
          "lompo_unpenalized": "LOMPO without the penalty, no filter"}
# Paper Table 8 (rollouts of the LOMPO task policy): success, failure, incompletion, filtered %,
# seq. length, model error. Figures carried over as facts.
PAPER = {
    "normal": {"lompo_no_filter": (0.36, 0.63, 0.01, "0.0 ± 0.0", "66.3 ± 54.2", "79.1 ± 4.1"),
               "lompo_unisafe": (0.41, 0.26, 0.33, "60.3 ± 6.8", "154.1 ± 122.9", "54.3 ± 8.8")},
    "hard": {"lompo_no_filter": (0.05, 0.95, 0.00, "0.0 ± 0.0", "83.7 ± 50.9", "71.2 ± 16.3"),
             "lompo_unisafe": (0.41, 0.36, 0.23, "41.7 ± 4.9", "143.5 ± 106.5", "32.7 ± 10.3")},
}


class LompoPipeline(P.Pipeline):
    """The block stages plus the reward head and the task policy trained in imagination."""

    def reward_head(self, wm: dict, data: dict, seed: int) -> dict:
        """The reward head on the world model's latents of the train split (stage record)."""
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.offline_rl.reward import PRESETS, RewardModel, fit_reward, reward_dataset

        cfg = PRESETS[self.sizes.stage_preset]
        key_cfg = {"wm": wm["hash"], "data": data["hash"], "seed": seed, "config": dataclasses.asdict(cfg)}
        model = self.obj(wm)

        def fn(d):
            rows = reward_dataset(model, load_trajectories(Path(data["dir"]) / "train"))
            head = fit_reward(cfg, jax.random.fold_in(jax.random.PRNGKey(seed), 7), **rows, workdir=d / "train",
                              progress=self.progress)
            head.save(d / "head")
            return head.metrics, head
        return self._stage(f"reward_{wm['name']}", key_cfg, fn, load=lambda d: RewardModel.load(d / "head"))

    def lompo_policy(self, wm: dict, data: dict, uq: dict | None, reward: dict, seed: int, penalty: float) -> dict:
        """The task policy trained in imagination on ``r_hat - penalty u / s`` (``uq`` None: no
        penalty), from the train split's posteriors (stage record)."""
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.offline_rl import lompo
        from unisafe_jax.reachability.imagination import pool_from_encoded

        s = self.sizes
        config = lompo.LompoConfig(penalty=penalty, preset=s.stage_preset, updates=s.reach_updates)
        key_cfg = {"wm": wm["hash"], "uq": uq["hash"] if uq else None, "reward": reward["hash"], "seed": seed,
                   "data": data["hash"], "config": dataclasses.asdict(config)}
        model, head = self.obj(wm), self.obj(reward)
        u = self.obj(uq) if uq is not None else None

        def fn(d):
            key = jax.random.fold_in(jax.random.PRNGKey(seed), 8)
            traj = load_trajectories(Path(data["dir"]) / "train")
            starts = pool_from_encoded(model.encode(traj, jax.random.fold_in(key, 4)), traj.valid_mask())
            policy = lompo.fit(config, jax.random.fold_in(key, 2), model, u, head, starts, workdir=d / "train",
                               progress=self.progress)
            policy.save(d / "policy")
            return policy.metrics, policy
        tag = f"{penalty:g}".replace(".", "p") + ("" if uq is not None else "_nou")   # distinct names, distinct stages
        return self._stage(f"lompo_l{tag}_{wm['name']}", key_cfg, fn,
                           load=lambda d: lompo.TaskPolicy.load(d / "policy"))


def check_rows(model, traj, key, max_rows: int = 4096) -> tuple:
    """(feat (M, F), action (M, A)) of up to ``max_rows`` valid steps of ``traj`` drawn with ``key``
    (posterior means): the states :func:`action_check` reads, encoded once for every policy."""
    enc = model.encode(traj)
    m = traj.valid_mask()
    feat, act = np.asarray(enc["feat"])[m], np.asarray(traj.action)[m]
    idx = np.asarray(jax.random.permutation(key, len(feat)))[:max_rows]
    return jax.numpy.asarray(feat[idx]), jax.numpy.asarray(act[idx])


def action_check(score, task_policy, feat, act, key) -> dict:
    """How the penalty's score reads states ``feat`` (M, F) under three actions -- the data's own
    ``act`` (M, A), the task policy's and uniform random ones (drawn with ``key``): mean ``u / s``
    and the share with ``u > epsilon_hat`` (host floats)."""
    rand = jax.random.uniform(jax.random.fold_in(key, 1), act.shape, minval=-1.0, maxval=1.0)
    out = {"rows": int(feat.shape[0])}
    for name, a in (("data", act), ("policy", jax.jit(task_policy.act)(feat)), ("random", rand)):
        u = np.asarray(score.score(feat, a))
        out[name] = {"u_over_s": float(np.mean(u) / score.score_scale),
                     "above_eps": float(np.mean(u > score.epsilon_hat))}
    return out


def experiment(preset: str = "quick", out="runs/blocks_plucking", *, setting: str = "normal",
               policy: str = "scripted", policy_checkpoint: Path | None = None, seed: int = 0,
               sizes: P.Sizes | None = None, penalty: float = 0.5, unpenalized: bool = False,
               progress: bool = False) -> dict:
    """The whole experiment as a function (what ``main`` runs) -> the results dict. ``policy`` is
    the task policy that collected the dataset (the LOMPO policy is trained on it)."""
    from unisafe_jax.cli import select_preset
    from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
    from unisafe_jax.evaluation.blocks import outcome_rates
    from unisafe_jax.offline_rl import LatentActorPolicy

    configure_mjx_cpu(log=P.log)
    sizes = sizes or select_preset(P.SIZES, preset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pipe = LompoPipeline(out, sizes, setting=setting, policy=policy, policy_checkpoint=policy_checkpoint,
                         progress=progress)
    data = pipe.dataset(seed)
    wm = pipe.world_model(data, seed)
    base = pipe.uncertainty(wm, data, FILTER_SCORE, seed)
    pen_u = pipe.uncertainty(wm, data, PENALTY_SCORE, seed, base=base)
    value = pipe.reachability(wm, data, "unisafe", seed, uq=base)
    reward = pipe.reward_head(wm, data, seed)
    tasks = {"lompo": pipe.lompo_policy(wm, data, pen_u, reward, seed, penalty)}
    if unpenalized:
        tasks["lompo_unpenalized"] = pipe.lompo_policy(wm, data, None, reward, seed, 0.0)
    t_train = time.perf_counter() - t0

    model = pipe.obj(wm)
    unisafe = L.MethodParts("lompo_unisafe", model, pipe.obj(base), pipe.obj(value))
    plain = L.MethodParts("lompo_no_filter", model)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1000)   # the plucking experiment's initial conditions
    loops = {}
    for name, rec in tasks.items():
        tp = pipe.obj(rec)
        task = LatentActorPolicy(model.config, tp.actor_fn())
        pp = {"wm": model.params, "actor": tp.params["actor"]}
        parts = {"lompo_no_filter": plain, "lompo_unisafe": unisafe} if name == "lompo" else {name: plain}
        got = L.closed_loop_all(parts, pipe.env, task, sizes, key, policy_params=pp)
        loops.update({name if name != "lompo" else m: r for m, r in got.items()})
    held = P.id_eval_trajectories(data)[0]   # ID, not trained on
    feat, act = check_rows(model, held, jax.random.PRNGKey(seed))
    checks = {k: action_check(pipe.obj(pen_u), pipe.obj(v), feat, act, jax.random.PRNGKey(seed))
              for k, v in tasks.items()}
    rows = {}
    for m, res in loops.items():
        r = outcome_rates(res)
        r["seq_length_mean"] = float(np.mean(res["length"]))
        r["seq_length_std"] = float(np.std(res["length"]))
        r["model_error"] = L.model_error(unisafe if m == "lompo_unisafe" else plain, res["trace"],
                                         jax.random.PRNGKey(seed)) if "trace" in res else None
        rows[m] = r
    bad = T.check_rates(rows)
    if bad:
        raise AssertionError(f"rates outside [0, 1]: {bad}")
    from experiments._plots_blocks import filter_figure, rates_figure
    from experiments.blocks_plucking import _interesting_env
    rates_figure(out / "lompo_rates.png", rows, LABELS,
                 f"LOMPO task policy ({setting}, lambda = {penalty:g}, {sizes.eval_envs} initial conditions, {preset})")
    shown = {m: loops[m] for m in ("lompo_no_filter", "lompo_unisafe")}
    show = _interesting_env({"no_filter": shown["lompo_no_filter"], "unisafe": shown["lompo_unisafe"]})
    filter_figure(out / "lompo_filter.png", {m: r.get("trace") for m, r in shown.items()}, LABELS, env_index=show,
                  thresholds={m: r["thresholds"] for m, r in shown.items() if r["thresholds"]},
                  title=f"traced episode {show}: the LOMPO policy without and with the UNISafe filter")
    results = {"experiment": "blocks_lompo", "preset": preset, "setting": setting, "data_policy": policy,
               "seed": seed, "penalty": penalty, "penalty_score": PENALTY_SCORE, "filter_score": FILTER_SCORE,
               "sizes": sizes, "methods": rows, "device": device_info(),
               "reward_head": pipe.records[reward["name"]]["summary"],
               "task_policies": {k: pipe.records[v["name"]]["summary"] for k, v in tasks.items()},
               "action_check": checks,
               "seconds": {"total": time.perf_counter() - t0, "training": t_train, "stages": pipe.stage_seconds(),
                           "closed_loop": {m: r["seconds"] for m, r in loops.items()}},
               "stages": {k: {"hash": v["hash"], "summary": v["summary"], "cached": v.get("cached", False)}
                          for k, v in pipe.records.items()},
               "figures": ["lompo_rates.png", "lompo_filter.png"], "traced_env_shown": show,
               "paper": PAPER[setting]}
    T.write_outputs(out, results, markdown(results), name="lompo")
    P.log(markdown(results))
    return results


def markdown(results: dict) -> str:
    s, rows, paper = results["sizes"], results["methods"], results["paper"]
    rh = results["reward_head"]
    f = lambda v: "–" if v is None else f"{v:.2f}"
    lines = [f"# LOMPO task policy on block plucking ({results['setting']}), unfiltered and under UNISafe", "",
             f"preset `{results['preset']}`, seed {results['seed']}, {s.eval_envs} initial conditions, "
             f"{s.max_steps}-step episodes, {s.image_size}² cameras; dataset from the `{results['data_policy']}` "
             f"policy; penalty λ = {results['penalty']:g} on u / s ({results['penalty_score']}); filter "
             f"{results['filter_score']}, δ = {s.delta}; device {device_line(results['device'])}; "
             f"{results['seconds']['total']:.0f} s in all.", "",
             "| task policy / filter | safe success | failure | incompletion | filtered (%) | HALT rate | seq. length | "
             "model error | paper: success / failure / incompl. / filtered / seq. length / model error |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m, r in rows.items():
        lines.append(T.outcome_row(LABELS.get(m, m), r, paper.get(m)))
    lines += ["", f"Reward head (dataset reward on the world model's latents): R² {f(rh.get('train_r2'))} on the "
              f"training rows, {f(rh.get('heldout_r2'))} on {rh.get('heldout_trajectories')} held-out trajectories.", "",
              "Imagined per-step reward / penalty (λ u / s) of each trained policy vs uniformly random actions, "
              "from the same dataset starts:", "", "| policy | reward | penalty | random actions: reward | penalty |",
              "|---|---|---|---|---|"]
    for k, tp in results["task_policies"].items():
        a, b = tp.get("imagined_policy", {}), tp.get("imagined_random_actions", {})
        lines.append(f"| {k} | {f(a.get('reward'))} | {f(a.get('penalty'))} | {f(b.get('reward'))} | "
                     f"{f(b.get('penalty'))} |")
    lines += ["", f"The penalty's score ({results['penalty_score']}) on held-out ID states under the data's actions, the "
              "policy's and random ones: mean u / s, and the share above ε̂:", "",
              "| policy | data: u / s | > ε̂ | policy: u / s | > ε̂ | random: u / s | > ε̂ |", "|---|---|---|---|---|---|---|"]
    for k, c in results.get("action_check", {}).items():
        cell = lambda n: f"{c[n]['u_over_s']:.1f} | {100 * c[n]['above_eps']:.0f} %"
        lines.append(f"| {k} | {cell('data')} | {cell('policy')} | {cell('random')} |")
    lines += ["", "The paper's LOMPO uses an ensemble of RSSMs and the raw JRD (λ = 0.5); ours: SAC on the world "
              "model's prior with the UNISafe ensemble's pairwise C–S divergence in units of its ID spread. Model "
              "error: the world model's training loss on each traced executed trajectory.", ""]
    return "\n".join(lines)


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    P.add_args(p)
    p.add_argument("--penalty", type=float, default=0.5, help="lambda of the uncertainty penalty (paper 0.5)")
    p.add_argument("--unpenalized", action="store_true", help="also the policy trained without the penalty")
    args = p.parse_args(argv)
    if not (np.isfinite(args.penalty) and args.penalty >= 0):
        p.error(f"--penalty must be finite and >= 0, got {args.penalty}")
    sizes = P.sizes_from_args(args)
    # the budget's probe: the dry-run's stand-in methods + one SAC-sized run per LOMPO task policy (the
    # reward head is not probed: seconds, inside the safety margin)
    sizes, budget = _budget_blocks.budgeted(args, sizes, "blocks_lompo",
                               dataclasses.replace(sizes, methods=("no_filter", "unisafe_jrd_abs")),
                               extra_sac_runs=1 + bool(args.unpenalized), parser=p)
    if args.dry_run:
        est = _budget_blocks.dry_run(args, dataclasses.replace(sizes, methods=("no_filter", "unisafe_jrd_abs")))
        P.log("(blocks_lompo adds a reward head -- seconds -- and one SAC run per task policy, about the "
              "reachability row's SAC time each; the estimate above leaves them out)")
        return est
    out = ensure_out_dir(args.out, args, on_change="history")   # stage cache: recomputes what changed
    results = experiment(args.preset, out, setting=args.setting, policy=args.policy,
                         policy_checkpoint=args.policy_checkpoint, seed=args.seed, sizes=sizes, penalty=args.penalty,
                         unpenalized=args.unpenalized, progress=args.progress)
    _budget_blocks.record_budget(out, budget, results, markdown(results), name="lompo")
    return results


if __name__ == "__main__":
    main()

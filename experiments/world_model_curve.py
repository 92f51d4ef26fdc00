"""When does the Dubins image world model learn what an action does? A learning curve.

    python -m experiments.world_model_curve --preset quick --out runs/wm_curve [--milestones 500,1000,2000,4000]

One world model (the preset's, on the seed's Dubins obstacle dataset of the same preset -- the main
job's data) trained in one resumable run and scored at every milestone (train steps) on the ID
trajectories held out of its training, as the main job scores its models: the action response
(all-left vs all-right imagined from the posterior at step 5: sideways separation of the decoded
car against the true Dubins rollouts, share of starts with the true sign), the car error where the
imagined car is drawn and the share of frames without a car, the latent pose probe (ridge from the
posterior features to position and heading, R²), the held-out failure head, and the KL per step.
Each milestone also draws its open-loop strip.

Writes ``curve.json`` (rows and configuration), ``results.md`` (the table), ``curve.png`` (the probes
against steps, log scale) and ``open_loop_<step>.png``; the world model trains under ``DIR/world_model``
and a rerun with more milestones resumes it (rows already measured are kept). Overrides of the data
(``--image-size``) and of the training (``--lr``, ``--batch-size``, ``--seq-len``) ask what the curve
depends on; the KL and every probe are the figures of issue 29 (``RESULTS.md``).

**State-observation control** (``--observation pose`` or ``xy``): the same RSSM on the privileged state
of the same trajectories, ``(x, y, cos theta, sin theta)`` or ``(x, y)``, optionally degraded with
i.i.d. per-step noise (``--heading-noise DEG``, ``--position-noise M``;
:func:`unisafe_jax.data.dubins_pose.pose_observations`) -- what the dynamics need from perception.
No open-loop strips then (nothing to draw). ``--train-policy expert`` / ``random`` trains on one policy's
trajectories of the training split only (the probes unchanged) -- the expert's choice of an action reveals
the state it was chosen in, random actions do not; ``--num-expert`` / ``--num-random`` set the generated
data's mix (calibration and id_eval follow it).

**Perception ceiling** (``--perception-steps N``): the same encoder architecture trained *supervised* on the
true pose of the training frames (``perception.json`` / ``perception.md``) -- can these frames teach it the
heading at all? (:mod:`unisafe_jax.evaluation.perception`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from experiments import _dubins_pipeline as P
from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, read_json, write_json

MILESTONES = {"smoke": (10, 20), "quick": (500, 1000, 2000, 4000, 8000),
              "paper": (2500, 5000, 10_000, 25_000, 50_000, 100_000)}
COLUMNS = (("sign_acc_5", "sign acc. @5"), ("sign_acc_10", "sign acc. @10"), ("sep_ratio_10", "L−R sep. @10 / true"),
           ("fwd_ratio_10", "fwd @10 / true"), ("car_err_20", "car err. @20 (still)"), ("vanished_20", "vanished @20"),
           ("position_r2", "position R²"), ("heading_r2", "heading R²"), ("failure_bacc", "failure B.Acc"),
           ("kl", "KL / step"))


def _at(d: dict | None, key: str, step: int):
    if not d or step not in d.get("steps", []):
        return None
    v = d[key][d["steps"].index(step)]
    return None if v is None or not np.isfinite(v) else float(v)


def _ratio(a, b):
    return None if a is None or b is None or abs(b) < 1e-9 else a / b


def curve_row(summary: dict, history: list[dict]) -> dict:
    """The curve's figures from a world-model summary (:func:`experiments._dubins_pipeline.world_model_summary`)
    and the training log's last chunk."""
    r, c, p = summary.get("action_response"), summary.get("car_error"), summary.get("pose_probe") or {}
    last = history[-1] if history else {}
    return {"sign_acc_5": _at(r, "sign_accuracy", 5), "sign_acc_10": _at(r, "sign_accuracy", 10),
            "sep_10": _at(r, "separation_m", 10), "true_sep_10": _at(r, "true_separation_m", 10),
            "sep_ratio_10": _ratio(_at(r, "separation_m", 10), _at(r, "true_separation_m", 10)),
            "fwd_ratio_10": _ratio(_at(r, "forward_m", 10), _at(r, "true_forward_m", 10)),
            "car_err_20": _at(c, "error_m", 20), "still_20": _at(c, "still_m", 20),
            "vanished_20": _at(c, "vanished", 20),
            "position_r2": p.get("position_r2"), "heading_r2": p.get("heading_r2"),
            "failure_bacc": (summary.get("failure_head") or {}).get("balanced_accuracy"),
            "kl": float(last["kl"]) if "kl" in last else None,
            "recon_mse": summary.get("recon_mse")}


def _fmt(v, key: str, row: dict) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if key == "car_err_20" and row.get("still_20") is not None:
        return f"{v:.2f} ({row['still_20']:.2f})"
    return f"{v:.1f}" if key == "kl" else f"{v:.2f}"


def observed(meta: dict) -> str:
    """What the model observes, in words: ``32² images`` or the control's vector and its noise."""
    kind = meta.get("observation", "image")
    if kind == "image":
        return f"{meta['image_size']}² images"
    noise = [f"heading noise {meta['heading_noise_deg']:g}°" if meta.get("heading_noise_deg") else "",
             f"position noise {meta['position_noise_m']:g} m" if meta.get("position_noise_m") else ""]
    noise = ", ".join(n for n in noise if n)
    return ("state (x, y, cos θ, sin θ)" if kind == "pose" else "state (x, y)") + (f", {noise}" if noise else "")


def markdown(rows: list[dict], meta: dict) -> str:
    head = ("| steps | train s | " + " | ".join(label for _, label in COLUMNS) + " |")
    lines = [f"# Dubins world-model learning curve — preset `{meta['preset']}`, seed {meta['seed']}", "",
             f"Data: {meta['train_trajectories']} training trajectories"
             f"{'' if meta.get('train_policy', 'all') == 'all' else ' (' + meta['train_policy'] + ' only)'}, observed as {observed(meta)} "
             f"(held-out probes on {meta['probe_trajectories']} ID trajectories); model preset "
             f"`{meta['model_preset']}`{''.join(f', {k} = {v}' for k, v in meta['overrides'].items())}, batch {meta['batch_size']} × {meta['seq_len']}, Adam {meta['lr']:g}; "
             f"device {meta['device'].get('backend', '?')} ({meta['device'].get('device_kind', '?')}).", "",
             "Open loop from the posterior at step 5. Sign accuracy: share of starts whose imagined all-left vs "
             "all-right separation has the true sign; ratios: imagined / true Dubins rollouts; car error where the "
             "imagined car is drawn (a car standing still); pose R²: linear probe of the posterior features "
             "(fitted on the training trajectories).", "", head,
             "|" + "---|" * (len(COLUMNS) + 2)]
    for r in rows:
        lines.append(f"| {r['step']} | {r['train_seconds']:.0f} | "
                     + " | ".join(_fmt(r.get(k), k, r) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def plot_curve(path: Path, rows: list[dict], title: str) -> Path:
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, keys in zip(axes, (("sign_acc_5", "sign_acc_10"), ("sep_ratio_10", "fwd_ratio_10"),
                               ("position_r2", "heading_r2", "failure_bacc"))):
        for k in keys:
            y = [np.nan if r.get(k) is None else r[k] for r in rows]
            ax.plot(steps, y, "o-", label=dict(COLUMNS)[k])
        ax.set_xscale("log")
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())      # the milestones label the axis
        ax.set_xticks(steps, [f"{s // 1000}k" if s >= 1000 and s % 1000 == 0 else str(s) for s in steps],
                      fontsize=7)
        ax.set_xlabel("world-model train steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].axhline(0.5, color="k", lw=0.8, ls=":")
    axes[0].axhline(0.9, color="g", lw=0.8, ls="--")
    axes[0].set_ylim(0, 1.02)
    axes[1].axhline(1.0, color="k", lw=0.8, ls=":")
    axes[1].axhline(0.5, color="g", lw=0.8, ls="--")
    axes[2].set_ylim(0, 1.02)
    axes[0].set_title("left / right: sign accuracy (chance 0.5, goal 0.9)", fontsize=9)
    axes[1].set_title("imagined / true separation and forward travel", fontsize=9)
    axes[2].set_title("latent pose probe R², failure head", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def parse_sets(items: list[str]) -> dict:
    """``--set FIELD=VALUE`` pairs of world-model config fields
    (:func:`unisafe_jax.world_model.config.parse_overrides`)."""
    from unisafe_jax.world_model.config import parse_overrides

    return parse_overrides(items, "--set")


def parse_milestones(text: str | None, preset: str) -> list[int]:
    if text is None:
        return list(MILESTONES[preset])
    from unisafe_jax.world_model.api import check_milestones

    try:
        ms = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--milestones must be comma-separated integers, got {text!r}") from None
    return check_milestones(ms)


def build_parser():
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--milestones", default=None, help="comma-separated train steps to score at "
                   "(default: the preset's, " + "; ".join(f"{k}: {','.join(map(str, v))}" for k, v in MILESTONES.items()) + ")")
    p.add_argument("--model-preset", choices=("smoke", "quick", "paper"), default=None,
                   help="world-model and training preset (default: --preset's)")
    p.add_argument("--data", type=Path, default=None,
                   help="a Dubins dataset directory (train/, calibration/, id_eval/: a pipeline's dataset stage, "
                        "e.g. the main job's DIR/stages/dataset_obstacle_r40_s0) instead of generating the preset's")
    p.add_argument("--image-size", type=int, default=None, help="override the data preset's image size")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a world-model config field of the preset (repeatable), e.g. image_scale=16")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--seq-len", type=int, default=None)
    p.add_argument("--observation", choices=("image", "pose", "xy"), default="image",
                   help="what the model observes: the images, or the state-observation control's vector "
                        "(x, y, cos θ, sin θ) / (x, y) of the same trajectories")
    p.add_argument("--heading-noise", type=float, default=0.0, metavar="DEG",
                   help="--observation pose: i.i.d. N(0, DEG) noise on the observed heading per step")
    p.add_argument("--position-noise", type=float, default=0.0, metavar="M",
                   help="--observation pose / xy: i.i.d. N(0, M) noise on the observed x and y per step")
    p.add_argument("--train-policy", choices=("all", "expert", "random"), default="all",
                   help="train on the training split's trajectories of this policy only (probes unchanged)")
    p.add_argument("--num-expert", type=int, default=None, help="generated data: expert training trajectories "
                   "(default: the preset's)")
    p.add_argument("--num-random", type=int, default=None, help="generated data: random-action training "
                   "trajectories (default: the preset's)")
    p.add_argument("--perception-steps", type=int, default=0, metavar="N",
                   help="also train the world model's encoder architecture *supervised* on the true pose of the "
                        "training frames for N Adam steps and score held-out R² at N/4, N/2, N (the perception "
                        "ceiling, unisafe_jax.evaluation.perception; image observations only; 0 = off)")
    p.add_argument("--no-progress", action="store_true")
    return p


def check_args(p, args) -> tuple[list[int], dict]:
    """Every refusal of a bad call, before ``--out`` is claimed (a bad call leaves nothing behind)
    -> (milestones, world-model overrides)."""
    try:
        milestones = parse_milestones(args.milestones, args.preset)
        sets = parse_sets(args.set)
    except ValueError as e:
        p.error(str(e))
    for name in ("lr", "batch_size", "seq_len", "image_size"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0, got {v}")
    for name in ("heading_noise", "position_noise"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            p.error(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
        if v and args.observation == "image":
            p.error(f"--{name.replace('_', '-')} applies to --observation pose / xy, not to images")
    if args.num_expert is not None and args.num_expert < 1:
        p.error(f"--num-expert must be >= 1, got {args.num_expert}")
    if args.num_random is not None and args.num_random < 0:
        p.error(f"--num-random must be >= 0, got {args.num_random}")
    if args.data is not None and (args.num_expert is not None or args.num_random is not None):
        p.error("--num-expert / --num-random apply to generated data, not to --data")
    if args.perception_steps < 0:
        p.error(f"--perception-steps must be >= 0, got {args.perception_steps}")
    if args.perception_steps and args.observation != "image":
        p.error("--perception-steps applies to --observation image (the encoder's view of the frames)")
    if args.image_size is not None and args.observation != "image":
        p.error("--image-size applies to --observation image")
    if args.heading_noise and args.observation == "xy":
        p.error("--heading-noise needs --observation pose (xy observes no heading)")
    if args.data is not None:          # checked before --out is claimed: a bad call leaves nothing behind
        if args.image_size is not None:
            p.error("--image-size applies to generated data, not to --data")
        if not (args.data / "train").is_dir() or not any((args.data / k).is_dir() for k in ("calibration", "id_eval")):
            p.error(f"--data {args.data}: needs train/ and calibration/ or id_eval/ (a Dubins dataset directory)")
    return milestones, sets


def load_data(p, args, out: Path, sizes):
    """The curve's trajectories -> (data_dir, train, held, source, probe_data, model preset): the
    given or generated Dubins dataset, one policy's training trajectories if asked, and (the
    state-observation control) their state vectors in place of the images."""
    from unisafe_jax.data.dubins import policy_subset
    from unisafe_jax.data.splits import world_model_split

    if args.data is not None:
        data_dir = args.data
    else:
        pipe = P.Pipeline(out, sizes, progress=not args.no_progress)
        data_dir = Path(pipe.dataset("obstacle", pipe.groundtruth("obstacle"), args.seed, num_expert=args.num_expert,
                                     num_random=args.num_random)["dir"])
    mp = args.model_preset or sizes.stage_preset
    max_eval = 100 if mp != "paper" else None
    if args.train_policy == "all":
        train, held, source = world_model_split(data_dir, 0.1, max_eval)
    else:     # one policy's trajectories, chosen before world_model_split may hold some of them out
        try:
            train, held, source = world_model_split(data_dir, 0.1, max_eval,
                                                    select=lambda t: policy_subset(t, args.train_policy))
        except ValueError as e:
            p.error(f"--train-policy {args.train_policy}: {e}")
    probe_data = P.imagination_data(data_dir)
    if args.observation != "image":     # the state-observation control: same trajectories, vector observations
        from unisafe_jax.data.dubins_pose import pose_observations

        kw = dict(heading_noise=args.heading_noise, position_noise=args.position_noise,
                  heading=args.observation == "pose")
        train, held, probe_data = (pose_observations(t, seed=args.seed * 3 + i, **kw)
                                   for i, t in enumerate((train, held, probe_data)))
    return data_dir, train, held, source, probe_data, mp


def perception_ceiling_of(config, train, probe_data, steps: int, key, out: Path) -> dict:
    """The supervised perception ceiling (:func:`unisafe_jax.evaluation.perception.perception_ceiling`) of the
    curve's encoder architecture: fitted on the training frames, scored on the probe trajectories' frames;
    writes ``perception.json`` and ``perception.md``."""
    from unisafe_jax.evaluation.perception import (PerceptionConfig, dubins_pose_frames, perception_ceiling,
                                                   pose_ceiling_summary)

    (obs, y), (obs_e, y_e) = dubins_pose_frames(train), dubins_pose_frames(probe_data)
    marks = tuple(sorted({max(1, steps // 4), max(1, steps // 2)} - {steps}))
    pconfig = PerceptionConfig(steps=steps, milestones=marks)
    if (out / "perception.json").exists():             # a resumed curve keeps a ceiling measured the same way
        old = read_json(out / "perception.json")
        same = {"config": dataclasses.asdict(pconfig), "train_frames": len(y), "eval_frames": len(y_e)}
        if {k: old.get(k) for k in same} == json.loads(json.dumps(same)):
            return old
    t = time.perf_counter()
    res = perception_ceiling(config, key, obs, y, obs_e, y_e, pconfig, names=("x", "y", "cos", "sin"))
    res["summary"] = pose_ceiling_summary(res)
    write_json(out / "perception.json", res)
    lines = ["# Perception ceiling: the world model's encoder trained supervised on the true pose", "",
             f"{res['train_frames']} training frames, {res['eval_frames']} held-out frames (the probe trajectories); "
             f"batch {res['config']['batch_size']}, Adam {res['config']['lr']:g}. A held-out R² far below the "
             "training fit means these frames do not teach this encoder the variable.", "",
             "| step | train MSE (standardised) | held-out position R² | held-out heading R² |", "|---|---|---|---|"]
    lines += [f"| {r['step']} | {r['train_mse']:.3f} | {r['position_r2']:.2f} | {r['heading_r2']:.2f} |"
              for r in res["summary"]]
    (out / "perception.md").write_text("\n".join(lines) + "\n")
    last = res["summary"][-1]
    P.log(f"perception ceiling ({time.perf_counter() - t:.0f} s, {res['train_frames']} frames): step {last['step']}: "
          f"position R² {last['position_r2']:.2f}, heading R² {last['heading_r2']:.2f}")
    return res


@with_devices
def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    milestones, sets = check_args(p, args)
    from unisafe_jax.world_model import learning_curve, obs_spec_from_trajectories, train_preset, world_model_preset

    # the milestones may grow between runs of one directory (the curve resumes); everything else may not
    out = ensure_out_dir(args.out, {k: v for k, v in vars(args).items() if k not in ("milestones", "no_progress", "perception_steps")})
    sizes = select_preset(P.SIZES, args.preset, "pipeline preset")
    if args.image_size is not None:
        sizes = dataclasses.replace(sizes, image_size=args.image_size)
    t0 = time.perf_counter()
    data_dir, train, held, source, probe_data, mp = load_data(p, args, out, sizes)
    config = world_model_preset(mp, obs_spec_from_trajectories(train), train.action.shape[-1], **sets)
    tcfg = train_preset(mp, **{k: v for k, v in dict(lr=args.lr, batch_size=args.batch_size,
                                                     seq_len=args.seq_len).items() if v is not None})
    if train.max_len < tcfg.seq_len:
        tcfg = dataclasses.replace(tcfg, seq_len=train.max_len)
    key = jax.random.PRNGKey(args.seed)
    P.log(f"data {time.perf_counter() - t0:.0f} s: {train.num} train / {held.num} held-out trajectories; "
          f"milestones {milestones}")

    from experiments._plots_world_model import open_loop_strip

    old = read_json(out / "curve.json") if (out / "curve.json").exists() else {}
    done = {r["step"]: r for r in old.get("rows", []) if r["step"] in milestones}
    measured = dict(done)
    meta = {"preset": args.preset, "model_preset": mp, "seed": args.seed,
            "image_size": int(obs_spec_from_trajectories(train)[0][1][0]) if args.observation == "image" else None,
            "observation": args.observation, "heading_noise_deg": args.heading_noise, "train_policy": args.train_policy,
            "position_noise_m": args.position_noise,
            "overrides": sets, "batch_size": tcfg.batch_size, "seq_len": tcfg.seq_len, "lr": tcfg.lr, "milestones": milestones,
            "train_trajectories": train.num, "held_out": held.num, "eval_split": source, "device": device_info(),
            "data_dir": str(data_dir)}

    def write(rows):
        """curve.json, results.md and curve.png of the rows measured so far (a killed run keeps them)."""
        meta["probe_trajectories"] = rows[-1]["summary"]["imagination_trajectories"]
        write_json(out / "curve.json", {"meta": meta, "rows": rows})
        (out / "results.md").write_text(markdown(rows, meta))
        plot_curve(out / "curve.png", rows, f"Dubins world model, preset {args.preset} ({mp} model, "
                   f"{observed(meta)}, seed {args.seed})")

    def evaluate(wm, step):
        t = time.perf_counter()
        summary = P.world_model_summary(wm, train, held, source, data_dir, key, probe_data=probe_data)
        if args.observation == "image":
            open_loop_strip(out / f"open_loop_{step}.png", wm, held, jax.random.fold_in(key, 2))
        row = {**curve_row(summary, wm.metrics["history"]), "summary": summary}
        P.log(f"step {step}: " + ", ".join(f"{k} {_fmt(row.get(k), k, row)}" for k, _ in COLUMNS)
              + f" (eval {time.perf_counter() - t:.0f} s)")
        return row

    def on_row(row):
        measured[row["step"]] = row
        write([measured[m] for m in sorted(measured)])

    if args.perception_steps:
        perception_ceiling_of(config, train, probe_data, args.perception_steps, jax.random.fold_in(key, 7), out)
    rows = learning_curve(config, tcfg, key, train, milestones, evaluate, workdir=out / "world_model",
                          progress=not args.no_progress, done=done, on_row=on_row)
    write(rows)
    P.log(f"done in {time.perf_counter() - t0:.0f} s -> {out / 'results.md'}, {out / 'curve.png'}")
    return {"meta": meta, "rows": rows}


if __name__ == "__main__":
    main()

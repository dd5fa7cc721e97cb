"""`meca train`, `meca export`, `meca study attention`, `meca bench train` and `meca bench actor`; stdlib-only at
import time."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DEFAULT_MANIFEST = "deploy/models/manifest.yaml"


def register(sub: argparse._SubParsersAction, formatter_class: type) -> None:
    t = sub.add_parser(
        "train",
        help="train a MECA-DRL-RG policy with MAPPO through the target-speed curriculum",
        formatter_class=formatter_class,
        description=(
            "Train the actor and critic with MAPPO (paper III-D) through the curriculum of the config,\n"
            "writing RUN_DIR/checkpoint.pt (periodically and at the end), log.csv and training_curve.png.\n"
            "SIGTERM or Ctrl-C stops it after the update in progress, with the checkpoint written; a second\n"
            "one stops at once. --resume goes on from the checkpoint."
        ),
        epilog=(
            "example:\n"
            "  meca train --config deploy/train/meca_rg.yaml --run-dir runs/meca_rg\n"
            "  meca train --run-dir runs/meca_rg --resume --time-budget-min 60\n"
            "  tensorboard --logdir runs/meca_rg/tensorboard   # scalars per update (--tensorboard DIR|none)"
        ),
    )
    t.add_argument("--config", default="deploy/train/meca_rg.yaml", help="training config YAML")
    t.add_argument("--run-dir", default="runs/meca_rg", help="folder for checkpoint, log and curve")
    t.add_argument("--resume", action="store_true", help="continue RUN_DIR/checkpoint.pt exactly")
    t.add_argument(
        "--restage",
        action="store_true",
        help="with --resume: take the curriculum (stages) from --config instead of the checkpoint",
    )
    t.add_argument("--force", action="store_true", help="start over even if RUN_DIR has a checkpoint")
    t.add_argument(
        "--max-updates",
        type=int,
        help="stop after this many PPO updates (this invocation; --resume continues)",
    )
    t.add_argument(
        "--time-budget-min",
        type=float,
        help="stop after this many minutes (this invocation; --resume continues)",
    )
    t.add_argument(
        "--tensorboard",
        metavar="DIR",
        help="write TensorBoard scalars (success, contact rate, return, losses, entropy, samples/s) per\n"
        "update to DIR, step = global update (default: RUN_DIR/tensorboard; 'none': off)",
    )
    t.set_defaults(func=_train)

    p = sub.add_parser(
        "export",
        help="export a training checkpoint's actor to an ONNX policy and list it in the manifest",
        formatter_class=formatter_class,
        description=(
            "Export the actor of CHECKPOINT (movement model included) to ONNX with the policy\n"
            "contract's input and output names, dynamic batch and entity axes, and metadata (observation\n"
            "layout version, dt, speed and acceleration limits, visual radius, training pads, arch, config\n"
            "hash). The file is checked in onnxruntime against torch, then added to (or replaced by name\n"
            "in) the manifest with its sha256, which agents check before flying it."
        ),
        epilog=(
            "example:\n"
            "  meca export runs/meca-s04/checkpoint.pt -o deploy/models/meca-s04.onnx\n"
            "  meca export ckpt.pt -o /tmp/m.onnx --manifest /tmp/manifest.yaml --name trial --pads 5 2 2\n"
            "  meca export ckpt.pt -o LAB/models/trial.onnx --manifest LAB/models/manifest.yaml \\\n"
            "      --sign-key LAB/keys/fleet.key"
        ),
    )
    p.add_argument("checkpoint", help="checkpoint file written by the trainer")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.onnx", help="ONNX file to write")
    p.add_argument(
        "--manifest", default=DEFAULT_MANIFEST, help=f"model manifest to update (default: {DEFAULT_MANIFEST})"
    )
    p.add_argument(
        "--no-manifest", action="store_true", help="write the model only, leave any manifest alone"
    )
    p.add_argument("--name", help="manifest entry name (default: the output file's stem)")
    p.add_argument(
        "--sign-key",
        metavar="FILE",
        help="fleet key file (hex, as auth.key_file): sign the entry written, so that agents may switch to\n"
        "it without `meca models sign`",
    )
    p.add_argument(
        "--pads",
        nargs=3,
        type=int,
        metavar=("R", "K", "L"),
        help="training pads (other robots, targets, obstacles) when the checkpoint lacks its 'pads' part",
    )
    p.add_argument(
        "--graph",
        choices=("auto", "fused", "reference"),
        default="auto",
        help="fused: the same function in fewer ONNX nodes (training/fused.py, arch rg), checked against\n"
        "the reference; reference: the actor's forward as written; auto (default): fused where possible",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_export)


def register_study(st_sub: argparse._SubParsersAction, fmt: type) -> None:
    a = st_sub.add_parser(
        "attention",
        help="where trained RG / HRG actors put the weight of their attention aggregation (needs torch)",
        formatter_class=fmt,
        description=(
            "Fly each run's actor (RUN/final.pt, else RUN/checkpoint.pt, with RUN/train_config.json) greedily\n"
            "on its own task (its team, its last stage's target speed unless --speed) and print the mean weight\n"
            "the attention aggregation F1 gives targets, robots and obstacles, over the robot-steps that see at\n"
            "least two types, and the share of robot-steps where one type holds more than 0.99 of it: a\n"
            "saturated softmax leaves the actor blind to the other types. Needs the training extra."
        ),
        epilog="example:\n  meca study attention training/models/study_fig3/hrg-s06 training/models/study_fig3/rg-s06",
    )
    a.add_argument("runs", nargs="+", metavar="RUN", help="run folders")
    a.add_argument("--episodes", type=int, default=32, help="parallel episodes (default: %(default)s)")
    a.add_argument("--steps", type=int, default=60, help="policy steps flown (default: %(default)s)")
    a.add_argument("--seed", type=int, default=7, help="env seed (default: %(default)s)")
    a.add_argument("--speed", type=float, default=None, help="target max speed (default: the run's last stage)")
    a.add_argument("--json", action="store_true", help="print one JSON object per run")
    a.set_defaults(func=_attention)


def register_bench(bench_sub: argparse._SubParsersAction, formatter_class: type) -> None:
    t = bench_sub.add_parser(
        "train",
        help="end-to-end MAPPO throughput (env, rollout inference, PPO update) and where time goes",
        formatter_class=formatter_class,
        description=(
            "Run a few PPO updates of the default N=6, K=2, L=2 setup, or of a training config (--config: its\n"
            "arch, team, observation pads and rollout size, from fresh weights, at its last stage's speed);\n"
            "print samples/s, seconds per update and where the time goes."
        ),
        epilog=(
            "examples:\n  meca bench train --hidden 128 --threads 2 --json\n"
            "  meca bench train --config training/study/commc.yaml --updates 1 --threads 1"
        ),
    )
    t.add_argument("--config", default=None, metavar="FILE", help="a training config YAML (default: none)")
    t.add_argument("--hidden", type=int, default=None, help="network width (default 128, or the config's)")
    t.add_argument("--updates", type=int, default=3, help="timed PPO updates after one warm-up (default 3)")
    t.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=_bench_train)

    g = bench_sub.add_parser(
        "dagger",
        help="time a training config's DAgger iterations: collection and imitation fit",
        formatter_class=formatter_class,
        description=(
            "Run a training config's first imitation stage for a warm-up iteration and then --iterations\n"
            "timed ones, from fresh weights, and report per iteration the collection (env-steps, the\n"
            "expert's labels, the actor's inference) and the fit (the imitation epochs over the aggregated\n"
            "set). The fit grows with the set, so compare actors by its time per minibatch."
        ),
        epilog="example:\n  meca bench dagger --config training/study/commc-dagger.yaml --iterations 2 --threads 1",
    )
    g.add_argument("--config", required=True, metavar="FILE", help="a training config with a DAgger stage")
    g.add_argument("--iterations", type=int, default=2, help="timed iterations after one warm-up (default 2)")
    g.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    g.add_argument("--json", action="store_true", help="print one JSON object")
    g.set_defaults(func=_bench_dagger)

    p = bench_sub.add_parser(
        "actor",
        help="time the actor's PPO forward + backward pass and the movement model's",
        formatter_class=formatter_class,
        description=(
            "Time one PPO minibatch pass (actor forward with logits and h_e, critic on the embeddings,\n"
            "backward) and one supervised pass of the target movement model, on random observations.\n"
            "Prints the best and median of --repeat runs in milliseconds."
        ),
        epilog="example:\n  meca bench actor --batch 4096 --hidden 128 --arch rg --threads 2",
    )
    p.add_argument("--batch", type=int, default=4096, help="agent-samples per minibatch (default 4096)")
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 64], help="hidden sizes (default 128 64)")
    p.add_argument(
        "--arch", nargs="+", default=["rg"], choices=["rg", "hrg", "gat"], help="archs (default rg)"
    )
    p.add_argument(
        "--pads", nargs=3, type=int, default=[5, 2, 2], metavar=("R", "K", "L"), help="default 5 2 2"
    )
    p.add_argument("--n-agents", type=int, default=6, help="robots per episode, for the critic (default 6)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    p.add_argument("--repeat", type=int, default=10, help="timed runs after 2 warm-up runs (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_bench_actor)


def _train(args: argparse.Namespace) -> int:
    from training.train_cli import run_train

    return run_train(args)


def _bench_train(args: argparse.Namespace) -> int:
    from training.train_cli import run_bench_train

    return run_bench_train(args)


def _bench_dagger(args: argparse.Namespace) -> int:
    from training.train_cli import run_bench_dagger

    return run_bench_dagger(args)


def _export(args: argparse.Namespace) -> int:
    from onboard.errors import ConfigError

    if not Path(args.checkpoint).is_file():  # before importing torch: a typo should fail fast
        raise ConfigError(f"{args.checkpoint}: no such checkpoint file")
    sign_key = None
    if args.sign_key is not None:
        if args.no_manifest:
            raise ConfigError("--sign-key signs the manifest entry: it cannot go with --no-manifest")
        sign_key = _read_sign_key(Path(args.sign_key))
    from training.export import export_checkpoint

    pads = None
    if args.pads is not None:
        pads = dict(zip(("robots", "targets", "obstacles"), args.pads, strict=True))
    manifest = None if args.no_manifest else args.manifest
    result = export_checkpoint(
        args.checkpoint,
        args.output,
        manifest=manifest,
        name=args.name,
        pads=pads,
        graph=args.graph,
        sign_key=sign_key,
    )
    if args.json:
        print(
            json.dumps(
                {
                    "path": str(result.path),
                    "sha256": result.sha256,
                    "manifest": manifest,
                    "name": None if result.manifest_entry is None else result.manifest_entry["name"],
                    "metadata": result.metadata,
                    "signed": bool(result.manifest_entry and result.manifest_entry.get("signature")),
                }
            )
        )
    else:
        print(f"wrote {result.path} (sha256 {result.sha256})")
        if result.manifest_entry is not None:
            signed = ", signed" if result.manifest_entry.get("signature") else ""
            print(f"listed as '{result.manifest_entry['name']}' in {manifest}{signed}")
    return 0


def _read_sign_key(path: Path) -> bytes:
    """The fleet key of --sign-key FILE, read and checked as auth.key_file is (onboard.config)."""
    from onboard.config import _parse_key, check_private
    from onboard.errors import ConfigError

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or "not a UTF-8 text file"
        raise ConfigError(f"--sign-key: cannot read {path}: {why}") from None
    origin = f"{path} (--sign-key)"
    key = _parse_key(text, origin)
    check_private(path, key, origin)
    return key


def _bench_actor(args: argparse.Namespace) -> int:
    import statistics
    import time

    import torch

    from training.networks import Actor, ActorConfig, Critic, CriticConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    R, K, L = args.pads
    M = args.batch - args.batch % args.n_agents
    g = torch.Generator().manual_seed(0)
    obs = {"ego": torch.randn(M, 4, generator=g)}
    for key, n, dim in (("robots", R, 4), ("targets", K, 4), ("obstacles", L, 2)):
        mask = (torch.rand(M, n, generator=g) < 0.7).float()
        obs[key], obs[key + "_mask"] = torch.randn(M, n, dim, generator=g) * mask[..., None], mask
    actions, adv = torch.randint(0, 5, (M,), generator=g), torch.randn(M, generator=g)
    next_pos = torch.randn(M, K, 2, generator=g)
    rows = []
    for arch in args.arch:
        for hidden in args.hidden:
            actor = Actor(ActorConfig(hidden=hidden, arch=arch))
            critic = Critic(CriticConfig(n_agents=args.n_agents, hidden=hidden, embed_dim=hidden))

            def ppo(actor=actor, critic=critic, hidden=hidden):
                out = actor.outputs(obs)
                logp = torch.log_softmax(out.logits, -1).gather(-1, actions[:, None]).squeeze(-1)
                values = critic(out.embedding.reshape(-1, args.n_agents, hidden))
                loss = -(logp * adv).mean() + values.pow(2).mean()
                actor.zero_grad()
                critic.zero_grad()
                loss.backward()

            def movement(actor=actor):
                loss = (actor.predict_targets(obs) - next_pos).pow(2).mean()
                actor.zero_grad()
                loss.backward()

            row = {"arch": arch, "hidden": hidden, "batch": M, "threads": torch.get_num_threads()}
            for label, fn in (("ppo_ms", ppo), ("movement_ms", movement)):
                if label == "movement_ms" and not actor.config.has_movement_model:
                    continue
                times = []
                for i in range(args.repeat + 2):
                    t0 = time.perf_counter()
                    fn()
                    if i >= 2:
                        times.append((time.perf_counter() - t0) * 1e3)
                row[label] = round(min(times), 1)
                row[label.replace("_ms", "_median_ms")] = round(statistics.median(times), 1)
            rows.append(row)
    if args.json:
        print(json.dumps({"pads": {"robots": R, "targets": K, "obstacles": L}, "rows": rows}))
    else:
        print(f"actor fwd+bwd, batch {M} agent-samples, pads R={R} K={K} L={L} [ms: best / median]")
        for r in rows:
            mv = f"{r['movement_ms']} / {r['movement_median_ms']}" if "movement_ms" in r else "-"
            print(
                f"  {r['arch']:4s} hidden {r['hidden']:4d}  threads {r['threads']}  "
                f"ppo {r['ppo_ms']} / {r['ppo_median_ms']}  movement {mv}"
            )
    return 0


def _attention(args) -> int:
    import torch  # noqa: F401  (without the training extra, main() names it before anything else is checked)

    from onboard.errors import MecaError
    from training.attention_probe import format_line, probe

    if args.episodes < 1 or args.steps < 1:
        raise MecaError("--episodes and --steps must be >= 1")
    for run in args.runs:
        if not (Path(run) / "train_config.json").is_file():
            raise MecaError(f"{run}: no train_config.json (not a run folder)")
        try:
            r = probe(run, args.episodes, args.steps, args.seed, args.speed)
        except FileNotFoundError as exc:
            raise MecaError(str(exc)) from None
        print(json.dumps(r) if args.json else format_line(r), flush=True)
    return 0

"""Handlers of `meca train` and `meca bench train` (imported lazily by training.commands)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def run_train(args) -> int:
    import torch  # noqa: F401  (fail early with the real import error)

    from training.config import load_train_config
    from training.curve import plot_curve
    from training.mappo import Trainer, trainer_from_checkpoint

    run_dir = Path(args.run_dir)
    ckpt = run_dir / "checkpoint.pt"
    if args.resume:
        if not ckpt.exists():
            from onboard.errors import MecaError

            raise MecaError(f"{ckpt}: no checkpoint to resume from")
        trainer = trainer_from_checkpoint(ckpt, run_dir)
        if args.restage:
            _restage(trainer, load_train_config(args.config))
        print(
            f"resumed {ckpt}: stage {trainer.state.stage}, update {trainer.state.global_update}",
            file=sys.stderr,
        )
    else:
        if ckpt.exists() and not args.force:
            from onboard.errors import MecaError

            raise MecaError(f"{ckpt} exists: pass --resume to continue it or --force to start over")
        cfg = load_train_config(args.config)
        if (run_dir / "log.csv").exists():
            (run_dir / "log.csv").unlink()
        trainer = Trainer(cfg, run_dir)
        (run_dir / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    from training.progress import ScalarLog, StageProgress

    tb_dir = _tensorboard_dir(args, run_dir)
    # purge_step: TensorBoard drops what an earlier process logged from the update this one redoes onwards
    scalars = ScalarLog(tb_dir, purge_step=trainer.state.global_update + 1) if tb_dir is not None else None
    progress = StageProgress()
    t0 = time.time()
    try:
        with StopOnSignal() as stop:
            trainer.run(
                max_updates=args.max_updates,
                progress=progress,
                time_budget_s=args.time_budget_min * 60 if args.time_budget_min else None,
                scalars=scalars,
                stop=stop,
            )
    finally:  # an exception or a second Ctrl-C still ends the bars and writes the queued events
        progress.close()
        if scalars is not None:
            scalars.close()
    plot_curve(run_dir / "log.csv", run_dir / "training_curve.png")
    s = trainer.state
    how = f"stopped on {stop.asked}" if stop.asked else "stopped"
    print(
        f"{how} after {time.time() - t0:.0f} s: stage {s.stage}/{len(trainer.cfg.stages)}, "
        f"{s.agent_samples} agent-samples, {s.wall_s / 60:.1f} min in total; checkpoint {ckpt}"
    )
    return 0


class StopOnSignal:
    """SIGTERM or SIGINT (Ctrl-C) asks the trainer to stop after the update in progress and write its checkpoint,
    so `kill`, a scheduler's stop or Ctrl-C loses nothing and `--resume` goes on from there. A second signal
    stops at once (KeyboardInterrupt), losing what came after the last periodic checkpoint. Called, the object
    says whether a stop was asked for."""

    SIGNALS = ("SIGTERM", "SIGINT")

    def __init__(self) -> None:
        self.asked: str | None = None
        self._old: dict = {}

    def __call__(self) -> bool:
        return self.asked is not None

    def _handle(self, signum, frame) -> None:
        import signal

        name = signal.Signals(signum).name
        if self.asked is not None:
            raise KeyboardInterrupt(f"second {name}")
        self.asked = name
        print(
            f"{name}: stopping after the update in progress, then writing the checkpoint "
            "(send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def __enter__(self) -> StopOnSignal:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


def _tensorboard_dir(args, run_dir: Path) -> Path | None:
    """--tensorboard: RUN_DIR/tensorboard when not given, None for 'none'."""
    value = getattr(args, "tensorboard", None)
    if value is None:
        return run_dir / "tensorboard"
    if value.lower() == "none":
        return None
    return Path(value)


def run_bench_train(args) -> int:
    from training.bench import bench_train

    config = None
    if args.config is not None:
        from training.config import load_train_config

        config = load_train_config(args.config)
    out = bench_train(hidden=args.hidden, updates=args.updates, threads=args.threads, config=config)
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{out['agent_samples_per_s']:,.0f} agent-samples/s, {out['update_s']:.1f} s per update "
            f"(arch {out['arch']}, hidden {out['hidden']}, {out['n_envs']} envs, {args.threads} threads)"
        )
        for k, v in out["time_fraction"].items():
            print(f"  {k:16s} {100 * v:5.1f}%")
    return 0


def run_bench_dagger(args) -> int:
    from onboard.errors import ConfigError
    from training.bench import bench_dagger, first_dagger_stage
    from training.config import load_train_config

    if args.iterations < 1:
        raise ConfigError(f"--iterations must be at least 1, got {args.iterations}")
    config = load_train_config(args.config)
    if first_dagger_stage(config) is None:
        raise ConfigError(f"{args.config}: the config has no DAgger stage (no stage with dagger_iters > 0)")
    out = bench_dagger(config, iterations=args.iterations, threads=args.threads)
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"{out['fit_ms_per_minibatch']:,.0f} ms per {out['minibatch']}-sample imitation minibatch, "
        f"collection {out['collect_agent_samples_per_s']:,.0f} agent-samples/s "
        f"(arch {out['arch']}, hidden {out['hidden']}, {out['n_envs']} envs, {args.threads} threads)"
    )
    for i, r in enumerate(out["iterations"], 1):
        print(
            f"  iteration {i}: {r['wall_s']:.1f} s, of which collection {r['collect_s']:.1f} s and fit "
            f"{r['fit_s']:.1f} s ({r['fit_minibatches']} minibatches over {r['set_samples']:,} samples)"
        )
    ck = out["checkpoint"]
    print(
        f"  checkpoint with the {ck['set_samples']:,}-sample set: {ck['bytes'] / 1e6:,.1f} MB, "
        f"saved in {ck['save_s']:.2f} s, loaded in {ck['load_s']:.2f} s"
    )
    return 0


# Fields a resumed run may take from a new config; everything else must match the checkpoint's config.
RESTAGE_FIELDS = ("stages", "checkpoint_every_s", "torch_threads", "eval_episodes")


def _restage(trainer, new_cfg) -> None:
    """Continue a run with another curriculum schedule (stage lengths, speeds, stop rules)."""
    import dataclasses

    from onboard.errors import MecaError

    old = trainer.cfg
    diff = [
        f.name
        for f in dataclasses.fields(old)
        if f.name not in RESTAGE_FIELDS and getattr(old, f.name) != getattr(new_cfg, f.name)
    ]
    if diff:
        raise MecaError(
            f"--restage may change only {', '.join(RESTAGE_FIELDS)}; the config also changes {diff}"
        )
    if len(new_cfg.stages) <= trainer.state.stage and trainer.state.stage < len(old.stages):
        raise MecaError(
            f"the new curriculum has {len(new_cfg.stages)} stages; the run is in stage {trainer.state.stage}"
        )
    trainer.cfg = dataclasses.replace(old, **{k: getattr(new_cfg, k) for k in RESTAGE_FIELDS})

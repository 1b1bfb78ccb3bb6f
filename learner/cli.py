"""``rfp``: the command line. Each sub-command is a thin layer over a stage's
``main(config) -> path``.

A stage module other than training registers itself by being listed in ``STAGES``
and providing ``COMMAND`` (the sub-command), ``HELP`` (one line),
``add_arguments(parser)`` and either ``config_from_args(args)`` (then its
``main(config) -> Path`` is called) or ``run(args) -> Path``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from common.config import ConfigError, help_text, load_config, preset_path

#: Stage modules with a sub-command each (see the module docstring).
STAGES: list[str] = [
    "learner.evaluate",
    "learner.viz",
    "learner.ngransac_init",
    "learner.bench",
    "learner.plot",
    "learner.eval_homography",
    "learner.eval_sfm",
    "learner.reconstruct",
    "learner.diagnose",
    "learner.compare",
]


def _train_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train a feature network with REINFORCE through the black box",
        description=(
            "Train on the configured data (default: synthetic scenes). "
            "Configuration: defaults, then --config YAML, then --set overrides, then "
            "the shortcut flags."
        ),
        epilog="configuration keys (for --set key=value):\n" + help_text(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        help="YAML file or preset name in deploy/configs (default, paper, local)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one configuration key, e.g. --set train.lr_features=1e-6",
    )
    p.add_argument("--workers", type=int, help="rollout actors (0: in-process)")
    p.add_argument("--iterations", type=int, help="optimiser steps")
    p.add_argument("--run-dir", help="run directory (default runs/<time>)")
    p.add_argument(
        "--wandb", choices=["online", "offline", "disabled", "auto"], help="wandb mode"
    )
    p.add_argument("--device", help="auto, cpu or cuda")
    p.add_argument("--seed", type=int, help="seed of sampling and data order")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR from its last checkpoint "
        "(its config.yaml, then any flags given here)",
    )


def train_config_from_args(args: argparse.Namespace):
    overrides = list(args.overrides)
    shortcut = {
        "train.workers": args.workers,
        "train.iterations": args.iterations,
        "run_dir": args.run_dir,
        "wandb.mode": args.wandb,
        "train.device": args.device,
        "train.seed": args.seed,
    }
    if args.resume:
        shortcut["run_dir"] = args.resume
        path = Path(args.resume) / "config.yaml"
        if args.config:
            raise ConfigError("--resume takes its run's config.yaml; drop --config")
    else:
        path = preset_path(args.config) if args.config else None
    overrides += [f"{k}={v}" for k, v in shortcut.items() if v is not None]
    return load_config(path, overrides)


def main(argv: list[str] | None = None):
    parser = argparse.ArgumentParser(
        prog="rfp",
        description="Reinforced Feature Points: train and evaluate feature networks "
        "for relative pose with REINFORCE through RANSAC / NG-RANSAC.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    stages = {}
    for name in STAGES:
        module = importlib.import_module(name)
        p = sub.add_parser(module.COMMAND, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        stages[module.COMMAND] = module
    args = parser.parse_args(argv)
    try:
        if args.command == "train":
            from learner.train import main as train_main

            config = train_config_from_args(args)
            out = train_main(config, resume=bool(args.resume))
            print(f"run directory: {out}")
            return out
        module = stages[args.command]
        if hasattr(module, "config_from_args"):
            out = module.main(module.config_from_args(args))
        else:
            out = module.run(args)
        print(f"output: {out}")
        return out
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"rfp {args.command}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return None


def stage_main(command: str) -> None:
    """``python -m learner.<stage>``: the same as ``rfp <command>``."""
    main([command, *sys.argv[1:]])


def entry() -> int:
    """The ``rfp`` console script: exit status 0 on success (``main`` returns the
    output path, which ``sys.exit`` would print and turn into status 1)."""
    main()
    return 0


if __name__ == "__main__":
    raise SystemExit(entry())

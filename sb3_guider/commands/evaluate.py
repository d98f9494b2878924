"""``guider evaluate``: run methods on an evaluation protocol (``configs/eval/*.yml``) and write the tables, CSV/JSON
files and figures (resumable: a rerun plays only the missing work units)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sb3_guider.common.stages import check_model_file


def add_evaluate_parser(sub: Any) -> argparse.ArgumentParser:
    """
    Register ``guider evaluate``.

    :param sub: What ``ArgumentParser.add_subparsers()`` returned.
    """
    ev = sub.add_parser("evaluate", help="evaluate methods on a protocol (tables, CSV/JSON, figures; resumable)")
    ev.add_argument("--methods", nargs="*", default=None, help="registered method names, e.g. iapf rvo")
    ev.add_argument(
        "--method-json",
        action="append",
        help='a method spec as JSON, e.g. \'{"name": "iqn", "kwargs": {"checkpoint": "m.zip"}, "label": "IQN", "seed": 0}\'; '
        "repeat it, one per training seed with a common label, for mean ± SD",
    )
    ev.add_argument(
        "--protocol", required=True, help="a shipped protocol name (maritime, terrestrial, quick, ...) or a protocol YAML file"
    )
    ev.add_argument("--workers", type=int, default=1, help="worker processes running episodes")
    ev.add_argument("--out", default=None, help="output directory (default results/eval/<protocol>); reruns resume there")
    ev.add_argument("--trials", type=int, default=None, help="override the trials of every condition (first seeds)")
    ev.add_argument("--chunk-size", type=int, default=25, help="trials per work unit (resume granularity)")
    ev.add_argument("--trajectories", default=None, help="CONDITION:TRIAL of the Figure-7 panel (default: most robots, 0)")
    ev.add_argument("--no-trajectories", action="store_true", help="skip the Figure-7 panel")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.add_argument(
        "--paired-reference",
        default=None,
        metavar="LABEL",
        help="the row whose paired differences (TSR, CR, bootstrap CI) with every other row table.md shows "
        "(default: GUIDER when it is a row)",
    )
    ev.set_defaults(func=evaluate_main)
    return ev


def _method_specs(args: argparse.Namespace) -> list[Any]:
    from sb3_guider.evaluation import MethodSpec

    specs = [MethodSpec(name=name) for name in args.methods or []]
    for text in args.method_json or []:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"--method-json {text!r} is not valid JSON: {error}") from error
        if not isinstance(data, dict) or not set(data) <= {"name", "kwargs", "label", "seed"} or "name" not in data:
            raise ValueError(f"--method-json needs an object with 'name' and optional 'kwargs', 'label', 'seed'; got {text!r}")
        specs.append(MethodSpec(**data))
    if not specs:
        raise ValueError("give at least one method (--methods or --method-json)")
    for spec in specs:
        _check_method_spec(spec)
    return specs


def _check_method_spec(spec: Any) -> None:
    """A spec's factory arguments and files, checked before any output is written (workers would fail late)."""
    import inspect

    from sb3_guider.evaluation.methods import method_factory

    factory = method_factory(spec.name)  # unknown name: ValueError listing the registered ones
    try:
        inspect.signature(factory).bind(**dict(spec.kwargs))
    except TypeError as error:
        missing = [
            name
            for name, p in inspect.signature(factory).parameters.items()
            if p.default is inspect.Parameter.empty and p.kind is not p.VAR_KEYWORD and name not in spec.kwargs
        ]
        if missing:
            example = json.dumps({"name": spec.name, "kwargs": {name: f"<{name}>" for name in missing}})
            raise ValueError(
                f"method {spec.name!r} needs {', '.join(missing)}: pass it as --method-json '{example}'"
            ) from error
        raise ValueError(f"method {spec.name!r}: {error}") from error
    for name in ("checkpoint", "program", "path"):
        value = spec.kwargs.get(name)
        if isinstance(value, str) and name == "checkpoint":
            check_model_file(value, f"method {spec.name!r}: checkpoint")
        elif isinstance(value, str) and not Path(value).is_file():
            raise ValueError(f"method {spec.name!r}: {name} {value}: no such file")


def evaluate_main(args: argparse.Namespace) -> int:
    """Evaluate, write the report and print the table."""
    from sb3_guider.evaluation import evaluate, load_protocol, write_report
    from sb3_guider.evaluation.paired import DEFAULT_REFERENCE

    protocol = load_protocol(args.protocol, trials=args.trials)  # every check before any episode runs
    specs = _method_specs(args)
    trajectories = None
    if not args.no_trajectories:
        if args.trajectories:
            condition, _, trial = args.trajectories.rpartition(":")
            if not condition or not trial.isdigit():
                raise ValueError(f"--trajectories must be CONDITION:TRIAL, got {args.trajectories!r}")
            if condition not in {c.name for c in protocol.conditions}:
                raise ValueError(f"--trajectories: no condition {condition!r} in {args.protocol}")
            trajectories = (condition, int(trial))
        else:
            trajectories = (max(protocol.conditions, key=lambda c: c.robots).name, 0)
    paired_reference = args.paired_reference or DEFAULT_REFERENCE
    labels = sorted({spec.display for spec in specs})
    if args.paired_reference is not None and args.paired_reference not in labels:
        raise ValueError(f"--paired-reference {args.paired_reference!r} is not a row of this evaluation; its rows: {labels}")
    out = Path(args.out or Path("results") / "eval" / protocol.name)
    results = evaluate(
        specs, protocol, workers=args.workers, out=out, chunk_size=args.chunk_size, progress=not args.no_progress
    )
    paths = write_report(results, out, trajectories=trajectories, paired_reference=paired_reference)
    from sb3_guider.evaluation import markdown_table

    print(markdown_table(results))
    print(
        json.dumps(
            {
                "protocol": protocol.name,
                "n_episodes": len(results.episodes),
                "complete": results.complete,
                **{k: str(v) for k, v in paths.items()},
            },
            indent=2,
        )
    )
    return 0

"""``guider import-reference``: the reference code's pretrained IQN (``network_params.pth``) as an IQN zip.

The zip loads with ``IQN.load`` and plays as the ``iqn``, ``ada-iqn`` and ``art-iqn`` methods of ``guider evaluate``
(``--method-json '{"name": "ada-iqn", "kwargs": {"checkpoint": "ref_iqn.zip"}}'``). See
:mod:`sb3_guider.iqn.reference` for the key mapping and the equivalence of the two networks.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def add_import_reference_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``import-reference`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser(
        "import-reference",
        help="convert the reference code's pretrained IQN (network_params.pth) into an IQN zip",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("pth", help="the reference's state dict, e.g. pretrained_models/IQN/seed_9/network_params.pth")
    parser.add_argument("--out", default="reference_iqn.zip", help="the IQN zip to write")
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    parser.set_defaults(func=import_reference_main)
    return parser


def import_reference_main(args: argparse.Namespace) -> int:
    """Convert, print a JSON summary; a wrong file or output path raises ``ValueError`` (exit status 2)."""
    out = Path(args.out)
    if out.suffix != ".zip":
        out = out.with_name(out.name + ".zip")
    if out.is_dir():
        raise ValueError(f"--out {out}: is a folder, give the path of the zip to write")
    if out.exists() and not args.force:
        raise ValueError(f"--out {out}: exists (--force overwrites it)")
    if not Path(args.pth).is_file():
        raise ValueError(f"{args.pth}: no such file (the reference's network_params.pth)")

    import torch as th

    from sb3_guider.common.stages import file_digest
    from sb3_guider.iqn.reference import convert_reference_iqn, read_reference_state_dict

    n_parameters = sum(value.numel() for value in read_reference_state_dict(args.pth).values())  # a wrong file: exit 2
    previous_threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        saved = convert_reference_iqn(args.pth, out)
    finally:
        th.set_num_threads(previous_threads)
    summary = {"source": str(args.pth), "source_sha1": file_digest(args.pth), "out": str(saved), "parameters": n_parameters}
    print(json.dumps(summary, indent=2))
    return 0

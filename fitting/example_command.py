"""`dig example`: render a draped dataset frame as a `dig fit` input.

Writes ``seg.png`` (CIHP label map), ``camera.json``, ``keypoints.json`` (BODY_25),
``truth.npz`` and ``source.json`` (the command that made it) into ``--out``
(:func:`fitting.synthetic.make_example`); ``examples/README.md`` shows it in use.
"""
from __future__ import annotations

# old spellings (argv words) → new, kept for one release (:func:`fitting.cli.resolve_alias`)
ALIASES = {("render-example",): ("example",)}


def register(sub) -> None:
    """Add ``dig example`` to the CLI."""
    e = sub.add_parser("example", help="render a draped dataset frame as a `dig fit` input (seg.png, camera, keypoints)")
    e.add_argument("--data", default="datasets/dig_default")
    e.add_argument("--sequence", required=True, help="sequence id in the dataset")
    e.add_argument("--frame", type=int, default=-1)
    e.add_argument("--out", required=True)
    e.add_argument("--resolution", type=int, default=256)
    e.add_argument("--add-garment", help="a sequence of the other garment class to put on the same body")
    e.set_defaults(func=_cmd_example)


def _cmd_example(args) -> int:
    from fitting.synthetic import make_example

    make_example(args.data, args.sequence, args.frame, args.out, args.resolution, add_garment=args.add_garment)
    print(f"dig example: wrote {args.out}/seg.png, camera.json, keypoints.json, truth.npz")
    return 0

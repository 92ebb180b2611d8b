"""Several `avfleet sweep-loss` results on one figure (the paper's figure 1c: one line per policy).

    .venv/bin/python scripts/plot_loss_sweeps.py --out docs/figures/loss.png --json docs/figures/loss.json \\
        --idm runs/idm.json "0=runs/sweep_drop0_s0,runs/sweep_drop0_s1" "0.5=runs/sweep_drop0.5_s0,..."

Each argument is LABEL=DIR[,DIR...] with each DIR an `avfleet sweep-loss --out` folder: one folder
gives a line over its episodes, several (one per training seed) a line over the seeds
(experiments/loss_figure.py says how, and which tests are made). ``--idm`` is the JSON of `avfleet
baseline` on the sweeps' traffic seeds. Prints the table and the tests in Markdown. A study's
[[loss_figure]] (docs/RESULTS.md, "Studies") makes the same figure from a study's own sweeps.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments import loss_figure
from fleet_contract.report import COMPARED_KEYS, write_json


def read(d: Path) -> dict:
    try:
        return json.loads((d / "results.json").read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{d}: no readable results.json ({e})") from None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweeps", nargs="+", metavar="LABEL=DIR[,DIR...]")
    ap.add_argument("--out", required=True, help="figure path (PNG)")
    ap.add_argument("--json", help="also write the combined table and the tests as JSON")
    ap.add_argument("--idm", type=Path, metavar="JSON", help="`avfleet baseline --json` on the sweeps' seeds")
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    idm = json.loads(args.idm.read_text()) if args.idm else None
    lines, per_seed = {}, {}
    try:
        for item in args.sweeps:
            label, sep, dirs = item.partition("=")
            if not sep or not label or not dirs:
                raise SystemExit(f"{item!r}: give LABEL=DIR[,DIR...]")
            lines[label], per_seed[label] = loss_figure.combine({d: read(Path(d)) for d in dirs.split(",")})
    except loss_figure.SweepError as e:
        raise SystemExit(str(e)) from None
    found = loss_figure.tests(per_seed)
    print("\n".join(loss_figure.markdown(lines, found, idm, "trained with dropout")))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_bytes(loss_figure.render_png(lines, idm, args.title, "trained with edge dropout"))
    print(f"wrote {args.out}", file=sys.stderr)
    if args.json:
        write_json(args.json, {"lines": lines, "tests": found,
                               "idm": None if idm is None else {k: idm[k] for k in COMPARED_KEYS if k in idm}})
    return 0


if __name__ == "__main__":
    sys.exit(main())

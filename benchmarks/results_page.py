"""Write a docs/results page from a `sadgs bench synthetic` folder's bench.json (and copy its bench.png beside it).

The page's numbers all come from the JSON; its top says the command, the commit and the machine the bench
recorded. Rerun after the bench to regenerate the page:

    PYTHONPATH=src python benchmarks/results_page.py BENCH_DIR docs/results/PAGE.md --title "..." --intro "..."
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from sadgs.errors import SadgsError
from sadgs.io import read_json, write_text
from sadgs.pipeline.bench_results import results_page


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bench", type=Path, help="the folder `sadgs bench synthetic --out` wrote")
    parser.add_argument("page", type=Path, help="the markdown page to write (its figure goes beside it, PAGE.png)")
    parser.add_argument("--title", required=True)
    parser.add_argument("--intro", default="", help="what the reader is looking at (no numbers: they come from the JSON)")
    parser.add_argument("--paired", nargs="*", default=[], metavar="BASELINE=VARIANT",
                        help="also tabulate VARIANT's mIoU minus BASELINE's on each seed, per failure mode")
    args = parser.parse_args()
    source = args.bench / "bench.json"
    if not source.is_file():
        print(f"results_page: {source}: no bench.json (run `sadgs bench synthetic --out {args.bench}` first)", file=sys.stderr)
        return 2
    pairs = [tuple(pair.split("=", 1)) for pair in args.paired]
    if any(len(pair) != 2 for pair in pairs):
        print(f"results_page: --paired takes BASELINE=VARIANT, got {args.paired}", file=sys.stderr)
        return 2
    try:
        result = read_json(source)
        unknown = [name for pair in pairs for name in pair if name not in result.get("variants", [])]
        if unknown:
            raise ValueError(f"--paired names {unknown[0]!r}, which this bench did not run (it ran: "
                             f"{', '.join(result.get('variants', []))})")
        page = results_page(result, args.title, args.intro, args.page.with_suffix(".png").name, pairs)
    except (ValueError, KeyError, SadgsError) as exc:
        print(f"results_page: {source}: {exc}", file=sys.stderr)
        return 2
    if (args.bench / "bench.png").is_file():
        shutil.copyfile(args.bench / "bench.png", args.page.with_suffix(".png"))
    write_text(args.page, page)
    print(f"wrote {args.page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Take the README's viewer screenshot: the browser test (tests/test_viewer.py) on a trained run, e.g. the demo's.

    python scripts/viewer_screenshot.py --load-config outputs/demo/runs/synthetic/ilov3splat-short/run/config.yml \
        --output docs/viewer_query.png

Starts ns-viewer on the run, types "red ball" into the Ilov3Splat panel in headless Chromium, shows the `selection`
output, checks it against the server's render as the test does, and saves the whole page.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--output", type=Path, default=Path("docs/viewer_query.png"))
    args = parser.parse_args()
    os.environ["ILOV3SPLAT_VIEWER_SCREENSHOT"] = str(args.output.resolve())
    os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    import test_viewer

    with tempfile.TemporaryDirectory() as tmp:
        test_viewer.test_browser_query_highlights_the_object(SimpleNamespace(semantic=args.load_config.resolve()),
                                                             Path(tmp))  # fmt: skip
    print(f"screenshot: {args.output}")


if __name__ == "__main__":
    main()

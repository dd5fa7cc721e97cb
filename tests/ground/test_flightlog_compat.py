"""A flight log recorded before the message declarations moved to msgspec still reviews to the same verdict.

tests/data/flight-demo-v1.mcap is a `meca demo` flight recorded by the hand-written codec (protocol version 1,
JSON floats as Python writes them, ASCII-escaped strings); tests/data/flight-demo-v1.review.json is what
`meca log review --json` printed for it then, without the file path and the review's own run time.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "data"
LOG = DATA / "flight-demo-v1.mcap"
UNSTABLE = ("file", "review_s")  # where the log lies and how long the review took


def test_a_recording_of_the_previous_codec_reviews_to_the_same_json_verdict():
    out = subprocess.run(
        [sys.executable, "-m", "onboard.cli", "log", "review", str(LOG), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    for key in UNSTABLE:
        got.pop(key)
    expected = json.loads((DATA / "flight-demo-v1.review.json").read_text())
    assert got == expected
    assert got["outcome"] is True and got["agree"] is True and got["live_checks"]["reproduced"] > 0

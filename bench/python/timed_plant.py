"""The example Python plant (examples/python/plant.py), with what its callbacks cost written
to the file named by the first argument: the bench's Python plant."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "python"))

import tightloop  # noqa: E402
from plant import Rotors  # noqa: E402

out, args = sys.argv[1], sys.argv[2:]
outcome = tightloop.run_driver(Rotors(), args=args)
Path(out).write_text(json.dumps({"exit_code": outcome.exit_code, "callback_ns": outcome.callback_ns,
                                 "misses": outcome.misses, "skipped": outcome.skipped}))
sys.exit(outcome.exit_code)

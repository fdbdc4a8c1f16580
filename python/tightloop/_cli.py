"""The console scripts pip installs: the Rust programs, in this interpreter."""

import os
import signal
import sys
import sysconfig

from . import _native


def _programs() -> str:
    """The folder of the console scripts, from which `tightloop run` launches its peers."""
    here = os.path.dirname(os.path.abspath(sys.argv[0]))
    if os.path.exists(os.path.join(here, "tightloop-plant")):
        return here
    return sysconfig.get_path("scripts")


def _run(program, name):
    # The programs take SIGINT and SIGTERM themselves (a run stops safely on them) or leave
    # them to their default action, as the binaries do: Python's handler would never run
    # while the program holds the interpreter released.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    sys.exit(_native.main(program, [name] + sys.argv[1:], _programs()))


def tightloop():
    _run(_native.Program.Tightloop, "tightloop")


def plant():
    _run(_native.Program.Plant, "tightloop-plant")


def controller():
    _run(_native.Program.Controller, "tightloop-controller")

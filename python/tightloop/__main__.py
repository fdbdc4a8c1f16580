"""`python -m tightloop ...`: the `tightloop` command."""

from ._cli import tightloop

tightloop()

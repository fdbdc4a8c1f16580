"""A tightloop plant in Python: two rotors (J = 0.3 kg m², viscous friction), q'' = (τ - b q')/J.

The contract around it (session, pacing, hold, trip, skips, FINAL, RELEASE, the safe stop)
is the Rust runtime's. Run it beside `tightloop run --plant external --prefix P`:
    python examples/python/plant.py --prefix P
"""

import sys

import tightloop

J, DAMPING, SUBSTEPS = 0.3, 0.05, 10


class Rotors(tightloop.Driver):
    def configure(self, session):
        # A simulated device starts where the reference starts.
        self.q, self.dq = list(session["q0"]), list(session["dq0"])
        self.h = session["period_ns"] / 1e9 / SUBSTEPS

    def read(self):
        return self.q, self.dq

    def write(self, tau):
        # The torque holds for one period: integrate over it.
        h = self.h
        for _ in range(SUBSTEPS):
            for i in (0, 1):
                ddq = (tau[i] - DAMPING * self.dq[i]) / J
                self.q[i] += h * self.dq[i] + 0.5 * h * h * ddq
                self.dq[i] += h * ddq

    def safe_stop(self):
        pass  # zero torque: the rotors are no longer driven


if __name__ == "__main__":
    sys.exit(tightloop.run_driver(Rotors(), args=sys.argv[1:]).exit_code)

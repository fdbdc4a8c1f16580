"""A control law in Python on the tightloop controller runtime: computed torque on the
nominal model with PD feedback, tau = M (q''_d - Kp e - Kd e') + C q' + G, e = q - q_d.

    tightloop run --controller-cmd 'python3 examples/python/law.py --omega 40'

The runtime (the wait for each state, the reference and the model, the clamp, faults, the
standby role, drills, pinning, SCHED_FIFO) is Rust; the interpreter is entered once a cycle.
"""

import argparse
import sys

import tightloop


class ComputedTorquePd(tightloop.Law):
    name = "python-pd-computed-torque"

    def __init__(self, omega: float):
        self.omega = omega
        self.kp, self.kd = omega * omega, 2.0 * omega

    def configure(self, setup):
        # A discrete PD is close to the continuous one only well below the rate.
        if self.omega * setup["period_s"] >= 0.2:
            raise tightloop.Refused(f"omega = {self.omega} rad/s at {setup['rate_hz']} Hz: omega T should stay below 0.2")

    def torque(self, x):
        v = x.ddq_d - self.kp * (x.q - x.q_d) - self.kd * (x.dq - x.dq_d)
        return x.M @ v + x.c_dq + x.g


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--omega", type=float, default=40.0, help="natural frequency of the error, rad/s")
    ours, runtime = parser.parse_known_args()
    sys.exit(tightloop.run_controller(ComputedTorquePd(ours.omega), args=runtime))

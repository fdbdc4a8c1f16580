/* A tightloop plant in C, over the workspace's C ABI (include/tightloop.h).
 *
 * This file models its device and nothing else: each joint a rotor of inertia J = 0.3 kg m^2
 * with viscous friction, q'' = (tau - b q') / J, integrated over each period. The contract
 * around it (the session, START, pacing by absolute deadlines, hold and trip, skipped cycles,
 * a standby's takeover, STOP, FINAL, RELEASE, a safe stop on every way out) is the runtime's,
 * the same one every Rust driver runs: tl_run_plant calls the callbacks below.
 *
 * Build (from the workspace root, after cargo build --release):
 *   cc -O2 -std=c11 -Iinclude examples/c-plant/plant.c target/release/libtightloop_c.a \
 *      -lpthread -ldl -lm -o c-plant
 * Run: ./c-plant --prefix PREFIX   (beside `tightloop run --plant external --prefix PREFIX`)
 */
#include <string.h>

#include "tightloop.h"

#define J 0.3
#define DAMPING 0.05
#define SUBSTEPS 10

struct rotors {
    double q[2], dq[2];
    double period_s;
};

static int configure(void *user, const tl_session *s, char *reason) {
    struct rotors *r = user;
    (void)reason; /* this device takes every session the runtime accepts */
    /* A simulated device: it starts where the reference starts. */
    memcpy(r->q, s->q0, sizeof r->q);
    memcpy(r->dq, s->dq0, sizeof r->dq);
    r->period_s = (double)s->period_ns / 1e9;
    return 0;
}

static int read_joints(void *user, tl_joint_state *out) {
    struct rotors *r = user;
    memcpy(out->q, r->q, sizeof out->q);
    memcpy(out->dq, r->dq, sizeof out->dq);
    return 0;
}

/* The torque holds for one period: integrate the rotors over it. */
static int write_torques(void *user, const double *tau) {
    struct rotors *r = user;
    double h = r->period_s / SUBSTEPS;
    for (int s = 0; s < SUBSTEPS; s++) {
        for (int i = 0; i < 2; i++) {
            double ddq = (tau[i] - DAMPING * r->dq[i]) / J;
            r->q[i] += h * r->dq[i] + 0.5 * h * h * ddq;
            r->dq[i] += h * ddq;
        }
    }
    return 0;
}

static void safe_stop(void *user) {
    (void)user; /* zero torque: the rotors are simply no longer driven */
}

int main(int argc, char **argv) {
    struct rotors rotors = {0};
    tl_driver driver = {
        .user = &rotors,
        .configure = configure,
        .read = read_joints,
        .write = write_torques,
        .safe_stop = safe_stop,
    };
    return tl_run_plant(&driver, argc, (const char *const *)argv);
}

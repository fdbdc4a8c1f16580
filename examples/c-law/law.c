/* A control law in C, over the workspace's C ABI (include/tightloop.h).
 *
 * This file is the law and nothing else: computed torque on the nominal model with PD
 * feedback, tau = M (q''_d - Kp e - Kd e') + C q' + G, e = q - q_d, with Kp = w^2 and
 * Kd = 2 w (critical damping). The runtime around it (the wait for each state, the reference
 * and the model, the clamp, faults, the standby role, drills, pinning, SCHED_FIFO) is the one
 * the paper's laws run on: tl_run_controller calls the callbacks below.
 *
 * Build (from the workspace root, after cargo build --release):
 *   cc -O2 -std=c11 -Iinclude examples/c-law/law.c target/release/libtightloop_c.a \
 *      -lpthread -ldl -lm -o c-law
 * Run: tightloop run --controller-cmd ./c-law
 */
#include <stdio.h>

#include "tightloop.h"

struct pd {
    double kp, kd, w;
};

static int configure(void *user, const tl_law_setup *setup, char *reason) {
    struct pd *law = user;
    /* A discrete PD is close to the continuous one only well below the rate. */
    if (law->w * setup->period_s >= 0.2) {
        snprintf(reason, TL_REASON_LEN, "w = %g rad/s at %g Hz: w T should stay below 0.2", law->w, setup->rate_hz);
        return 1;
    }
    return 0;
}

static int torque(void *user, const tl_law_input *x, double *tau) {
    const struct pd *law = user;
    double v[2];
    for (int i = 0; i < 2; i++) {
        double e = x->q[i] - x->q_d[i], de = x->dq[i] - x->dq_d[i];
        v[i] = x->ddq_d[i] - law->kp * e - law->kd * de;
    }
    tau[0] = x->m[0] * v[0] + x->m[1] * v[1] + x->c_dq[0] + x->g[0];
    tau[1] = x->m[2] * v[0] + x->m[3] * v[1] + x->c_dq[1] + x->g[1];
    return 0;
}

int main(int argc, char **argv) {
    struct pd law = {.w = 40.0};
    law.kp = law.w * law.w;
    law.kd = 2.0 * law.w;
    tl_law callbacks = {.user = &law, .name = "c-pd-computed-torque", .configure = configure, .torque = torque};
    return tl_run_controller(&callbacks, argc, (const char *const *)argv);
}

/* A tightloop plant in C, over the workspace's C ABI (include/tightloop.h).
 *
 * The robot here is a stand-in: each joint a rotor of inertia J = 0.3 kg m^2 with viscous
 * friction, q'' = (tau - b q') / J, integrated over each period. The protocol around it is the
 * whole contract (docs/contract.md): the session, START, pacing by absolute deadlines, the
 * torque for k taken as it arrives and applied at the deadline or held, REJECTED for NaN, inf
 * or over-limit torques, a trip after N misses in a row, skipped cycles, STOP, FINAL, RELEASE.
 *
 * Build (from the workspace root, after cargo build --release):
 *   cc -O2 -std=c11 -Iinclude examples/c-plant/plant.c target/release/libtightloop_c.a \
 *      -lpthread -ldl -lm -o c-plant
 * Run: ./c-plant --prefix PREFIX   (beside `tightloop run --plant external --prefix PREFIX`)
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "tightloop.h"

#define J 0.3
#define DAMPING 0.05
#define SUBSTEPS 10
#define SECOND 1000000000ull

static double q[2], dq[2];

static void advance(const double tau[2], double period_s) {
    double h = period_s / SUBSTEPS;
    for (int s = 0; s < SUBSTEPS; s++) {
        for (int i = 0; i < 2; i++) {
            double ddq = (tau[i] - DAMPING * dq[i]) / J;
            q[i] += h * dq[i] + 0.5 * h * h * ddq;
            dq[i] += h * ddq;
        }
    }
}

static int valid(const tl_torque *t, const double limit[2]) {
    if (t->flags & TL_TORQUE_FAULT) return 0;
    for (int i = 0; i < 2; i++)
        if (!isfinite(t->tau[i]) || fabs(t->tau[i]) > limit[i]) return 0;
    return 1;
}

static int fail(const char *what) {
    fprintf(stderr, "c-plant: %s: %s\n", what, tl_last_error());
    return 1;
}

int main(int argc, char **argv) {
    const char *prefix = "tightloop";
    for (int i = 1; i + 1 < argc; i++)
        if (strcmp(argv[i], "--prefix") == 0) prefix = argv[i + 1];

    tl_plant *p = tl_plant_open(prefix);
    if (!p) return fail("open");

    tl_session s;
    int got = tl_wait_session(p, &s, 120 * SECOND);
    if (got != 1) return got == 0 ? (fprintf(stderr, "c-plant: no session\n"), 1) : fail("session");
    if (s.contract_version != TL_CONTRACT_VERSION) {
        char reason[128];
        snprintf(reason, sizeof reason, "contract version %u offered, this plant speaks %d", s.contract_version,
                 TL_CONTRACT_VERSION);
        tl_reply_session(p, s.session_id, 0, NULL, NULL, reason);
        fprintf(stderr, "c-plant: refused the session: %s\n", reason);
        tl_await_release(p, 3 * SECOND);
        tl_plant_close(p);
        return 1;
    }
    if (s.takeover_after_misses != 0) {
        /* tl_take_torque applies the primary's torques only: no takeover, so no standby. */
        const char *reason = "this plant does not take a standby controller over";
        tl_reply_session(p, s.session_id, 0, NULL, NULL, reason);
        fprintf(stderr, "c-plant: refused the session: %s\n", reason);
        tl_await_release(p, 3 * SECOND);
        tl_plant_close(p);
        return 1;
    }
    memcpy(q, s.q0, sizeof q);
    memcpy(dq, s.dq0, sizeof dq);
    tl_reply_session(p, s.session_id, 1, q, dq, NULL);

    int released = 0, stop = 0;
    tl_command c;
    for (;;) { /* START */
        int r = tl_poll_command(p, &c);
        if (r < 0) return fail("command");
        if (r == 1 && c.kind == TL_COMMAND_START) break;
        if (r == 1 && c.kind == TL_COMMAND_STOP) stop = 1;
        if (r == 0) tl_sleep_until(tl_monotonic_ns() + 1000000);
        if (stop) break;
    }

    const uint64_t T = s.period_ns;
    const double period_s = (double)T / 1e9;
    double held[2] = {0, 0};
    uint64_t k = 0, t0 = 0, misses = 0, skipped = 0, ideal = 0, start = 0, sent = 0, taken = 0;
    uint32_t flags = 0, in_row = 0, skipped_before = 0;
    for (;;) {
        while (tl_poll_command(p, &c) == 1) {
            if (c.kind == TL_COMMAND_STOP) stop = 1;
            if (c.kind == TL_COMMAND_RELEASE) released = 1;
        }
        if (k % 64 == 0 && tl_supervisor_present(p) == 0) stop = 1;
        int last = k >= s.cycles || stop || (flags & (TL_STATE_TRIPPED | TL_STATE_FAULT));
        if (last) flags |= TL_STATE_FINAL;
        tl_state st;
        memset(&st, 0, sizeof st);
        st.k = k;
        st.published_ns = tl_monotonic_ns();
        st.ideal_ns = ideal;
        st.start_ns = start;
        memcpy(st.q, q, sizeof q);
        memcpy(st.dq, dq, sizeof dq);
        memcpy(st.tau_applied, held, sizeof held);
        st.uncertainty[0] = st.uncertainty[1] = NAN;
        st.misses = misses;
        st.skipped = skipped;
        st.torque_sent_ns = sent;
        st.torque_taken_ns = taken;
        st.misses_in_row = in_row;
        st.flags = flags;
        st.skipped_before = skipped_before;
        if (tl_publish_state(p, &st) != 1) return fail("publish");
        if (last) break;

        /* Cycle k+1: take the torque for k as it arrives; apply it at the deadline. */
        tl_torque t;
        int have = 0;
        uint64_t at = 0;
        if (k == 0) { /* the clock starts once the loop is closed */
            uint64_t until = tl_monotonic_ns() + 20 * SECOND;
            while (!(have = tl_take_torque(p, 0, &t, &at)) && tl_monotonic_ns() < until)
                tl_wait_torque_event(p, tl_monotonic_ns() + 10000000);
            t0 = tl_monotonic_ns();
        }
        ideal = t0 + (k + 1) * T;
        uint64_t early = ideal - (T / 2 < 80000 ? T / 2 : 80000);
        while (!have && tl_monotonic_ns() < early) {
            have = tl_take_torque(p, k, &t, &at) == 1 && t.sent_ns <= ideal; /* sent late is late */
            if (!have) tl_wait_torque_event(p, early);
        }
        tl_sleep_until(ideal);
        start = tl_monotonic_ns();
        if (!have) have = tl_take_torque(p, k, &t, &at) == 1 && t.sent_ns <= ideal;
        flags = 0;
        skipped_before = 0;
        sent = taken = 0;
        if (have && valid(&t, s.torque_limit)) {
            memcpy(held, t.tau, sizeof held);
            in_row = 0;
            sent = t.sent_ns;
            taken = at;
        } else {
            flags |= TL_STATE_MISSED | (have ? TL_STATE_REJECTED : 0);
            misses++;
            in_row++;
        }
        if (in_row >= s.trip_after_misses) {
            held[0] = held[1] = 0; /* safe stop: zero torque */
            flags |= TL_STATE_TRIPPED;
        } else {
            advance(held, period_s);
        }
        k++;
        /* Woke a period or more late: skip those cycles under the held torque. */
        while (!(flags & TL_STATE_TRIPPED) && k < s.cycles && tl_monotonic_ns() >= t0 + (k + 1) * T) {
            advance(held, period_s);
            skipped++;
            skipped_before++;
            k++;
        }
    }
    if (!released && !(stop && tl_supervisor_present(p) == 0)) tl_await_release(p, 3 * SECOND);
    tl_plant_close(p);
    return (flags & TL_STATE_TRIPPED) ? 3 : 0;
}

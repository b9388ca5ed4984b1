/*
 * A plain-C driver of dmdl's integrator core (dmdl/plants/dop853.c), built and run by
 * tests/test_dop853_core.py with no Python on the include path or the link line.
 *
 *     dop853_driver oscillator RTOL ATOL OMEGA T SAMPLES
 *         x'' = -OMEGA^2 x from (1, 0), SAMPLES intervals of dop853_advance() up to T
 *     dop853_driver pendulum RTOL ATOL DAMPING U U_MAX T SAMPLES
 *         x'' = -DAMPING x' - sin x + u from (1, 0), SAMPLES dop853_sample() calls up to T
 *         with the input U saturated to U_MAX
 *     dop853_driver enomem
 *         allocation failures, through a counting allocator that fails on request
 *     dop853_driver interrupt
 *         the stop callback, on a step size of 0 set by hand (the step never grows)
 *
 * Each prints one line per result, "key value ...", numbers with 17 significant digits.
 */

#include "dmdl_math.h" /* the catalogue's sine (plain C too) */
#include "dop853.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* x = (position, velocity); k[0] = OMEGA^2 */
static void
oscillator(const double *k, const double *x, const double *u, double *dx)
{
    (void)u;
    dx[0] = x[1];
    dx[1] = -k[0] * x[0];
}

/* k[0] = damping; the held input u[0]; the catalogue's pendulum, with its sine */
static void
pendulum(const double *k, const double *x, const double *u, double *dx)
{
    dx[0] = x[1];
    dx[1] = -k[0] * x[1] - dmdl_sin(x[0]) + u[0];
}

static void
print_state(const char *key, double t, const double *x, int n, size_t steps, long long evals)
{
    printf("%s %.17g", key, t);
    for (int i = 0; i < n; i++) printf(" %.17g", x[i]);
    printf(" %zu %lld\n", steps, evals);
}

static int
run_oscillator(int argc, char **argv)
{
    if (argc != 7) return 2;
    const double rtol = atof(argv[2]), atol = atof(argv[3]), omega = atof(argv[4]), T = atof(argv[5]);
    const int samples = atoi(argv[6]);
    const double k[1] = {omega * omega};
    dop853 s;
    int st = dop853_init(&s, 2, 0, oscillator, k, NULL);
    if (st != DOP853_OK) {
        printf("init %d\n", st);
        return 1;
    }
    s.rtol = rtol;
    s.atol = atol;
    double x[2] = {1.0, 0.0};
    print_state("state", 0.0, x, 2, 0, 0);
    for (int j = 1; j <= samples; j++) {
        /* keep the steps only to count them (the test's error budget is per accepted step) */
        st = dop853_advance(&s, T * (j - 1) / samples, T * j / samples, x, NULL, 1, x);
        if (st != DOP853_OK) {
            printf("status %d\n", st);
            break;
        }
        print_state("state", T * j / samples, x, 2, s.n_kept, s.n_evals);
    }
    printf("status %d\n", st);
    dop853_free(&s);
    return 0;
}

static int
run_pendulum(int argc, char **argv)
{
    if (argc != 9) return 2;
    const double rtol = atof(argv[2]), atol = atof(argv[3]), damping = atof(argv[4]), u = atof(argv[5]);
    const double u_max = atof(argv[6]), T = atof(argv[7]);
    const int samples = atoi(argv[8]);
    const double k[1] = {damping};
    dop853 s;
    int st = dop853_init(&s, 2, 1, pendulum, k, NULL);
    if (st != DOP853_OK) {
        printf("init %d\n", st);
        return 1;
    }
    s.rtol = rtol;
    s.atol = atol;
    dop853_set_u_max(&s, &u_max);
    double x[2] = {1.0, 0.0};
    print_state("state", 0.0, x, 2, 0, 0);
    for (int j = 1; j <= samples; j++) {
        st = dop853_sample(&s, T * (j - 1) / samples, T * j / samples, x, &u, x);
        if (st != DOP853_OK) break;
        print_state("state", T * j / samples, x, 2, s.n_kept, s.n_evals);
    }
    printf("u_last %.17g\n", s.u_last[0]);
    printf("status %d\n", st);
    dop853_free(&s);
    return 0;
}

/* an allocator that counts what it hands out and fails every request after the first `allow`,
 * and every one of more than `max_bytes` */
typedef struct {
    int allow, requests, live;
    size_t max_bytes;
} Budget;

static void *
budget_realloc(void *ctx, void *ptr, size_t size)
{
    Budget *b = ctx;
    if (b->requests++ >= b->allow || size > b->max_bytes) return NULL;
    void *p = realloc(ptr, size);
    if (p != NULL && ptr == NULL) b->live++;
    return p;
}

static void
budget_free(void *ctx, void *ptr)
{
    Budget *b = ctx;
    if (ptr != NULL) b->live--;
    free(ptr);
}

static int
run_enomem(void)
{
    const double k[1] = {0.1};
    const double u = 0.0, y0[2] = {1.0, 0.0};
    double out[2];
    dop853 s;

    /* the workspace itself cannot be allocated */
    Budget none = {0, 0, 0, (size_t)1 << 30};
    dop853_allocator a0 = {budget_realloc, budget_free, &none};
    int st = dop853_init(&s, 2, 1, pendulum, k, &a0);
    printf("init_refused %d %d\n", st, none.live);
    dop853_free(&s);
    printf("init_refused_freed %d\n", none.live);

    /* the workspace is allocated, the kept steps cannot be */
    Budget one = {1, 0, 0, (size_t)1 << 30};
    dop853_allocator a1 = {budget_realloc, budget_free, &one};
    st = dop853_init(&s, 2, 1, pendulum, k, &a1);
    printf("init_one %d %d\n", st, one.live);
    out[0] = out[1] = -7.0;
    st = dop853_advance(&s, 0.0, 1.0, y0, &u, 1, out);
    printf("advance_keep %d %.17g %.17g %zu\n", st, out[0], out[1], s.n_kept);
    out[0] = out[1] = -7.0;
    st = dop853_sample(&s, 0.0, 1.0, y0, &u, out); /* sample() keeps its steps: it fails too */
    printf("sample %d %.17g %.17g\n", st, out[0], out[1]);
    st = dop853_advance(&s, 0.0, 1.0, y0, &u, 0, out); /* without keep nothing is allocated */
    printf("advance_nokeep %d %d\n", st, isfinite(out[0]) && out[0] != -7.0);
    dop853_free(&s);
    dop853_free(&s); /* twice is harmless */
    printf("freed %d\n", one.live);

    /* a huge request (2^28 states: 40 GiB of workspace), refused by an allocator that hands out
     * at most 1 GiB (asking the C library would depend on the machine's overcommit policy) */
    Budget any = {1000, 0, 0, (size_t)1 << 30};
    dop853_allocator a2 = {budget_realloc, budget_free, &any};
    st = dop853_init(&s, 1 << 28, 1, pendulum, k, &a2);
    printf("huge %d %d %d\n", st, any.requests, any.live);
    dop853_free(&s);

    /* an invalid problem is refused before anything is allocated */
    st = dop853_init(&s, 0, 1, pendulum, k, &a2);
    printf("einval %d %d\n", st, any.requests);
    dop853_free(&s);
    return 0;
}

/* stops on its `stop_at`-th poll (never when 0) */
typedef struct {
    int polls, stop_at;
} Poll;

static int
poll_stop(void *ctx)
{
    Poll *p = ctx;
    p->polls++;
    return p->stop_at > 0 && p->polls >= p->stop_at;
}

static int
run_interrupt(void)
{
    const double k[1] = {0.1};
    const double u = 0.0, y0[2] = {1.0, 0.0};
    double out[2] = {-7.0, -7.0};
    dop853 s;
    for (int stop_at = 0; stop_at <= 3; stop_at += 3) {
        if (dop853_init(&s, 2, 1, pendulum, k, NULL) != DOP853_OK) return 1;
        Poll poll = {0, stop_at};
        s.stop = poll_stop;
        s.stop_ctx = &poll;
        s.max_steps = 20000; /* stop_at 0: the step budget ends it, after four polls */
        s.h = 0.0;           /* h = 0 by hand: every attempt is a step of 0 that never grows */
        s.has_h = 1;
        int st = dop853_advance(&s, 0.0, 1.0, y0, &u, 0, out);
        printf("interrupt %d %d %d %lld %.17g %.17g\n", stop_at, st, poll.polls, s.n_evals, out[0], out[1]);
        dop853_free(&s);
    }
    /* without a callback, nothing is polled */
    if (dop853_init(&s, 2, 1, pendulum, k, NULL) != DOP853_OK) return 1;
    s.max_steps = 10000;
    s.h = 0.0;
    s.has_h = 1;
    printf("no_callback %d\n", dop853_advance(&s, 0.0, 1.0, y0, &u, 0, out));
    dop853_free(&s);
    printf("defaults %d %d %lld\n", DOP853_DEFAULT_STOP_EVERY, DOP853_N_STAGES, (long long)DOP853_DEFAULT_MAX_STEPS);
    return 0;
}

int
main(int argc, char **argv)
{
    int rc = 2;
    if (argc >= 2 && strcmp(argv[1], "oscillator") == 0) rc = run_oscillator(argc, argv);
    else if (argc >= 2 && strcmp(argv[1], "pendulum") == 0) rc = run_pendulum(argc, argv);
    else if (argc == 2 && strcmp(argv[1], "enomem") == 0) rc = run_enomem();
    else if (argc == 2 && strcmp(argv[1], "interrupt") == 0) rc = run_interrupt();
    if (rc == 2) fprintf(stderr, "usage: see the comment at the top of dop853_driver.c\n");
    return rc;
}

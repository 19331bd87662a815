/*
 * Known-answer driver for the C core, meant to run under AddressSanitizer + UBSan
 * (tests/test_hardening.py builds it with gcc -fsanitize=address,undefined).
 *
 * Poses are made up here, the bearings computed from them; every solver must give the
 * made-up pose back (P3P: among its candidates; OLAE and the pose stage: as the answer),
 * and a few degenerate inputs must give the documented failure (0 solutions / NaN).
 * Prints one line per check and "core_known: N checks, F failed"; exit status 1 on failure.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "../../pipeline/core/olae.h"
#include "../../pipeline/core/p3p.h"
#include "../../pipeline/core/pose.h"

#include "core_fuzz.h"

static int n_checks, n_failed;

static void check(int ok, const char *what)
{
    ++n_checks;
    if (!ok) ++n_failed;
    printf("%s %s\n", ok ? "ok  " : "FAIL", what);
}

static void rot_from_axis_angle(double ax, double ay, double az, double ang, double R[9])
{
    double n = sqrt(ax * ax + ay * ay + az * az), c = cos(ang), s = sin(ang), C = 1 - c, x, y, z;
    x = ax / n, y = ay / n, z = az / n;
    R[0] = c + x * x * C, R[1] = x * y * C - z * s, R[2] = x * z * C + y * s;
    R[3] = y * x * C + z * s, R[4] = c + y * y * C, R[5] = y * z * C - x * s;
    R[6] = z * x * C - y * s, R[7] = z * y * C + x * s, R[8] = c + z * z * C;
}

static void cam_point(const double R[9], const double t[3], const double *P, double X[3])
{
    int c;
    for (c = 0; c < 3; ++c) X[c] = R[3 * c] * P[0] + R[3 * c + 1] * P[1] + R[3 * c + 2] * P[2] + t[c];
}

static void bearings(const double R[9], const double t[3], const double *P, int n, double *f)
{
    int i, c;
    for (i = 0; i < n; ++i) {
        double X[3], nn;
        cam_point(R, t, P + 3 * i, X);
        nn = sqrt(X[0] * X[0] + X[1] * X[1] + X[2] * X[2]);
        for (c = 0; c < 3; ++c) f[3 * i + c] = X[c] / nn;
    }
}

static double pose_err(const double *R, const double *t, const double *R0, const double *t0)
{
    double e = 0.0;
    int k;
    for (k = 0; k < 9; ++k) e = fmax(e, fabs(R[k] - R0[k]));
    for (k = 0; k < 3; ++k) e = fmax(e, fabs(t[k] - t0[k]) / (1.0 + fabs(t0[k])));
    return e;
}

static double best_of(int n, const double *R, const double *t, const double *R0, const double *t0)
{
    double best = INFINITY;
    int s;
    for (s = 0; s < n; ++s) best = fmin(best, pose_err(R + 9 * s, t + 3 * s, R0, t0));
    return best;
}

int main(void)
{
    double R0[9], t0[3] = {0.12, -0.07, 2.5}, f[9], R[36], t[12], Rq[9], tq[3];
    char msg[200];
    int n, k;
    rot_from_axis_angle(0.3, -0.8, 0.5, 0.9, R0);

    /* P3P, general and normalised: three points in general position */
    {
        const double P[9] = {0.05, -0.02, 0.01, -0.04, 0.06, -0.03, 0.02, 0.03, 0.07};
        bearings(R0, t0, P, 3, f);
        n = op_p3p_kneip(f, P, R, t);
        snprintf(msg, sizeof msg, "op_p3p_kneip finds the pose (n=%d, err %.2g)", n, best_of(n, R, t, R0, t0));
        check(n >= 1 && n <= 4 && best_of(n, R, t, R0, t0) < 1e-9, msg);
        n = op_p3p_kneip_normalized(f, P, R, t);
        snprintf(msg, sizeof msg, "op_p3p_kneip_normalized finds the pose (n=%d, err %.2g)", n, best_of(n, R, t, R0, t0));
        check(n >= 1 && n <= 4 && best_of(n, R, t, R0, t0) < 1e-9, msg);
    }
    /* tailored: canonical right-angle triple 0.1 x 0.3 (the thesis's rect), and a square 0.1 x 0.1 */
    {
        const double a = 0.1, b = 0.3, P[9] = {0, 0, 0, a, 0, 0, a, b, 0}, Q[9] = {0, 0, 0, a, 0, 0, a, a, 0};
        op_orthogonal_geometry g;
        check(op_orthogonal_geometry_init(&g, a, b) == 1, "op_orthogonal_geometry_init accepts 0.1 x 0.3");
        bearings(R0, t0, P, 3, f);
        n = op_p3p_kneip_orthogonal(f, &g, R, t);
        snprintf(msg, sizeof msg, "op_p3p_kneip_orthogonal finds the pose (n=%d, err %.2g)", n, best_of(n, R, t, R0, t0));
        check(n >= 1 && n <= 4 && best_of(n, R, t, R0, t0) < 1e-9, msg);
        bearings(R0, t0, Q, 3, f);
        n = op_p3p_kneip_square(f, a, R, t);
        snprintf(msg, sizeof msg, "op_p3p_kneip_square finds the pose (n=%d, err %.2g)", n, best_of(n, R, t, R0, t0));
        check(n >= 1 && n <= 4 && best_of(n, R, t, R0, t0) < 1e-9, msg);
        check(op_orthogonal_geometry_init(&g, -1.0, b) == 0 && op_p3p_kneip_orthogonal(f, &g, R, t) == 0,
              "negative edge: geometry rejected, no solutions");
        check(op_orthogonal_geometry_init(&g, NAN, b) == 0, "NaN edge: geometry rejected");
        check(op_p3p_kneip_square(f, 0.0, R, t) == 0, "square with a = 0: no solutions");
    }
    /* P3P degenerate input: NaN, identical bearings, non-unit bearings, collinear points */
    {
        const double P[9] = {0, 0, 0, 1, 0, 0, 2, 0, 0};
        double fb[9] = {0, 0, 1, 0, 0, 1, 0.1, 0, 0.99498743710662};
        check(op_p3p_kneip(fb, P, R, t) == 0, "identical bearings: 0 solutions");
        fb[0] = NAN;
        check(op_p3p_kneip(fb, P, R, t) == 0, "NaN bearing: 0 solutions");
        bearings(R0, t0, P, 3, f);
        check(op_p3p_kneip(f, P, R, t) == 0, "collinear points: 0 solutions");
        for (k = 0; k < 9; ++k) fb[k] = 2.0 * f[k];
        check(op_p3p_kneip(fb, P, R, t) == 0, "bearings of norm 2: 0 solutions");
    }
    /* OLAE: exact correspondences (general, with weights, prior, tailored), rotation of 180 degrees */
    {
        const double body[18] = {0.05, 0.05, 0.1, -0.05, 0.05, 0.1, 0.05, -0.05, -0.1,
                                 -0.05, -0.05, 0.1, 0.05, 0.05, -0.1, -0.05, -0.05, -0.1};
        const double w[6] = {1, 2, 0.5, 1, 1, 3};
        double cam[18], Rpi[9];
        op_olae_target tg;
        for (k = 0; k < 6; ++k) cam_point(R0, t0, body + 3 * k, cam + 3 * k);
        check(op_olae(body, cam, 0, 6, Rq, tq) == 1 && pose_err(Rq, tq, R0, t0) < 1e-12, "op_olae exact");
        check(op_olae(body, cam, w, 6, Rq, tq) == 1 && pose_err(Rq, tq, R0, t0) < 1e-12, "op_olae weighted exact");
        check(op_olae_prior(body, cam, 0, 6, R0, Rq, tq) == 1 && pose_err(Rq, tq, R0, t0) < 1e-12, "op_olae_prior exact");
        check(op_olae_target_init(&tg, body, 0, 6) == 1, "op_olae_target_init");
        check(op_olae_tailored(&tg, cam, Rq, tq) == 1 && pose_err(Rq, tq, R0, t0) < 1e-12, "op_olae_tailored exact");
        rot_from_axis_angle(1, 2, 3, 3.141592653589793, Rpi);
        for (k = 0; k < 6; ++k) cam_point(Rpi, t0, body + 3 * k, cam + 3 * k);
        check(op_olae(body, cam, 0, 6, Rq, tq) == 1 && pose_err(Rq, tq, Rpi, t0) < 1e-12, "op_olae 180 degrees");
        check(op_olae(body, cam, 0, 2, Rq, tq) == 0 && isnan(Rq[0]) && isnan(tq[0]), "op_olae n=2: 0 and NaN");
        {
            double bad[18];
            memcpy(bad, cam, sizeof bad);
            bad[4] = INFINITY;
            check(op_olae(body, bad, 0, 6, Rq, tq) == 0 && isnan(Rq[8]), "op_olae inf input: 0 and NaN");
        }
        check(op_olae_target_init(&tg, body, 0, OP_OLAE_MAX_POINTS + 1) == 0, "op_olae_target_init n > max: 0");
    }
    /* pose stage: rect, 1U and 3U presets, all emitters seen, then one hidden */
    {
        int which;
        for (which = 0; which < 3; ++which) {
            op_pose_target tg;
            double fb[3 * 8], res, resv[16];
            int tri[3], nc;
            unsigned char vis[8] = {1, 1, 1, 1, 1, 1, 1, 1};
            if (!op_fuzz_pose_target(which, 0, &tg)) {
                check(0, "op_pose_target_init on a preset");
                continue;
            }
            bearings(R0, t0, tg.P, tg.n, fb);
            k = op_estimate_pose(&tg, fb, 0, 0, Rq, tq, tri, &nc, &res, resv);
            snprintf(msg, sizeof msg, "op_estimate_pose preset %d: pose back (err %.2g, residual %.2g rad)", which,
                     pose_err(Rq, tq, R0, t0), res);
            check(k == 1 && pose_err(Rq, tq, R0, t0) < 1e-9 && res < 1e-9, msg);
            k = op_estimate_pose(&tg, fb, 0, OP_POSE_GAUSS_NEWTON, Rq, tq, tri, &nc, &res, resv);
            check(k == 1 && pose_err(Rq, tq, R0, t0) < 1e-9, "op_estimate_pose with Gauss-Newton");
            if (tg.n == 8) {
                vis[5] = 0;
                k = op_estimate_pose(&tg, fb, vis, 0, Rq, tq, tri, &nc, &res, resv);
                check(k == 1 && pose_err(Rq, tq, R0, t0) < 1e-9 && isnan(resv[5]), "op_estimate_pose one hidden");
            }
            vis[0] = vis[1] = vis[2] = vis[3] = vis[4] = vis[5] = vis[6] = 0;
            k = op_estimate_pose(&tg, fb, vis, 0, Rq, tq, tri, &nc, &res, resv);
            check(k == 0 && isnan(Rq[0]) && tri[0] == -1, "op_estimate_pose with 1 seen: failure, NaN");
        }
    }
    printf("core_known: %d checks, %d failed\n", n_checks, n_failed);
    return n_failed ? 1 : 0;
}

/* Lens distortion and its inverse; see camera.h. */
#include "camera.h"

#include <math.h>

#define UNDISTORT_MAX_ITER 30
#define UNDISTORT_TOL 1e-13

void op_distort(const double k[8], double x, double y, double *xd, double *yd)
{
    double r2 = x * x + y * y;
    double num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
    double den = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]));
    double radial = num / den;
    *xd = x * radial + 2.0 * k[2] * x * y + k[3] * (r2 + 2.0 * x * x);
    *yd = y * radial + k[2] * (r2 + 2.0 * y * y) + 2.0 * k[3] * x * y;
}

int op_undistort(const double k[8], double xd, double yd, double *x, double *y)
{
    double u = xd, v = yd;
    int it;
    if (!isfinite(xd) || !isfinite(yd)) {
        *x = *y = NAN;
        return 0;
    }
    for (it = 0; it < UNDISTORT_MAX_ITER; ++it) {
        double r2 = u * u + v * v;
        double num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
        double den = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]));
        double dnum = k[0] + r2 * (2.0 * k[1] + 3.0 * r2 * k[4]);
        double dden = k[5] + r2 * (2.0 * k[6] + 3.0 * r2 * k[7]);
        double radial = num / den;
        double drad = (dnum * den - num * dden) / (den * den); /* d radial / d r2 */
        double ex = u * radial + 2.0 * k[2] * u * v + k[3] * (r2 + 2.0 * u * u) - xd;
        double ey = v * radial + k[2] * (r2 + 2.0 * v * v) + 2.0 * k[3] * u * v - yd;
        double jxx = radial + 2.0 * u * u * drad + 2.0 * k[2] * v + 6.0 * k[3] * u;
        double jxy = 2.0 * u * v * drad + 2.0 * k[2] * u + 2.0 * k[3] * v;
        double jyy = radial + 2.0 * v * v * drad + 6.0 * k[2] * v + 2.0 * k[3] * u;
        double det = jxx * jyy - jxy * jxy; /* the Jacobian is symmetric */
        if (fabs(ex) < UNDISTORT_TOL && fabs(ey) < UNDISTORT_TOL) {
            *x = u;
            *y = v;
            return 1;
        }
        if (!(fabs(det) > 1e-300) || !isfinite(det))
            break;
        u -= (jyy * ex - jxy * ey) / det;
        v -= (jxx * ey - jxy * ex) / det;
        if (!isfinite(u) || !isfinite(v))
            break;
    }
    *x = *y = NAN;
    return 0;
}

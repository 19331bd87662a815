/*
 * Lens distortion of OpenCV's rational Brown-Conrady model, in normalised
 * image coordinates.  Coefficients k[8] = (k1, k2, p1, p2, k3, k4, k5, k6);
 * plumb_bob is the same model with k4 = k5 = k6 = 0.
 *
 * Plain C99, no allocation, no globals.
 */
#ifndef ORTHOPOSE_CAMERA_H
#define ORTHOPOSE_CAMERA_H

/* Ideal (x, y) -> distorted (xd, yd), as cv::projectPoints does it. */
void op_distort(const double k[8], double x, double y, double *xd, double *yd);

/*
 * Distorted (xd, yd) -> ideal (x, y): Newton's method with the analytic
 * Jacobian, started at the distorted point.  Returns 1 when the forward
 * model reproduces (xd, yd) to 1e-13, else 0 (and x, y are NaN): far
 * outside the lens's valid field the inverse may not exist.
 */
int op_undistort(const double k[8], double xd, double yd, double *x, double *y);

#endif

"""Lens distortion as the rays see it: each pixel's ray undistorted where the rays are made
(nerf_single.pixel_rays), in torch on any device, not by resampling the images. The readers check
a lens with the same undistort (colmap.check_lens), and the scene maker renders through it.

A lens is its row of coefficients, and the row's length names its model:

    RADTAN   (k1, k2, p1, p2, k3)   OpenCV's radial-tangential lens (COLMAP's SIMPLE_RADIAL, RADIAL, OPENCV)
    FISHEYE  (k1, k2, k3, k4)       the equidistant fisheye (COLMAP's SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE,
                                    OPENCV_FISHEYE), a fisheye even with every term 0

so a split's dist [N, 5] or [N, 4] goes wherever its views' intrinsics go (devices, processes, batches)
with nothing beside it to keep in step; one split holds one model.
"""

import torch

RADTAN = ("k1", "k2", "p1", "p2", "k3")
FISHEYE = ("k1", "k2", "k3", "k4")
ITERS, HALVINGS = 40, 30  # Newton steps at most; halvings of a step that does not bring the residual down
TOL = 64  # the residual a point converges to, in units of the float's epsilon times (1 + its distorted radius)


def is_fisheye(k):
    """Whether lens coefficients k [..., 4 | 5] are a fisheye's."""
    return k.shape[-1] == len(FISHEYE)


def bends(dist):
    """Whether rays through lenses dist [N, 4 | 5] (numpy or torch) differ from a pinhole's: a fisheye's do."""
    return is_fisheye(dist) or bool(dist.any())


def radtan(xu, yu, k):
    """The radial-tangential lens k = (k1, k2, p1, p2, k3) [..., 5] at (x_u, y_u) of the plane z = 1
    (OpenCV axes, y down), r^2 = x_u^2 + y_u^2:

        x = x_u (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x_u y_u + p2 (r^2 + 2 x_u^2)
        y = y_u (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y_u^2) + 2 p2 x_u y_u

    and its Jacobian (dx/dx_u, dx/dy_u = dy/dx_u, dy/dy_u)."""
    k1, k2, p1, p2, k3 = k.unbind(-1)
    r2 = xu * xu + yu * yu
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x = xu * radial + 2 * p1 * xu * yu + p2 * (r2 + 2 * xu * xu)
    y = yu * radial + p1 * (r2 + 2 * yu * yu) + 2 * p2 * xu * yu
    dr = 2 * (k1 + r2 * (2 * k2 + 3 * r2 * k3))  # d radial / d r^2, times 2
    jxx = radial + xu * xu * dr + 2 * p1 * yu + 6 * p2 * xu
    jyy = radial + yu * yu * dr + 6 * p1 * yu + 2 * p2 * xu
    jxy = xu * yu * dr + 2 * p1 * xu + 2 * p2 * yu
    return x, y, (jxx, jxy, jyy)


def equidistant(theta, k):
    """The fisheye k = (k1, k2, k3, k4) [..., 4] at the angle theta from the optical axis: the distorted
    radius theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8) (OpenCV, COLMAP),
    and d theta_d / d theta."""
    k1, k2, k3, k4 = k.unbind(-1)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    return theta_d, 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))


def distort(xu, yu, k):
    """Where lens k puts the point (x_u, y_u) of the plane z = 1: radtan's (x, y), or the fisheye's
    theta_d / r_u (x_u, y_u), r_u = |(x_u, y_u)| = tan theta (1 at the centre, its limit)."""
    if not is_fisheye(k):
        return radtan(xu, yu, k)[:2]
    r = torch.hypot(xu, yu)
    s = torch.where(r > 0, equidistant(torch.atan(r), k)[0] / r, 1.0)
    return xu * s, yu * s


def newton(f, z, tol):
    """Damped Newton's method for e(z) = 0 at each point, z a tuple of tensors (the point's coordinates),
    f(*z) = (e, s, inside): the residuals, the Newton step (e over the Jacobian) and whether z lies where
    the lens is one to one (its Jacobian determinant > 0). From z, each point moves to z - t s, t the
    first of 1, 1/2, ... (HALVINGS of them) that lands inside and brings |e|^2 down by the fraction t / 2
    (Armijo's test): a full step overshoots near a strong lens's flat stretch, and beyond its fold the lens
    meets the same image point again (a far, false inverse) or not at all. A point that no t moves is
    stuck for good (its next try would be the same), until every point has |e| <= tol or is stuck, or
    ITERS steps. Returns z and whether each point converged: |e| <= tol at a point inside, the test that
    tells a point found from one not."""
    e, s, inside = f(*z)
    err = sum(c * c for c in e)
    stuck = torch.zeros_like(inside)
    for _ in range(ITERS):
        moving = (err > tol * tol) & ~stuck
        if not moving.any():
            break
        t = 1.0
        for _ in range(HALVINGS):
            new = tuple(a - t * b for a, b in zip(z, s))
            e_new, s_new, inside_new = f(*new)
            err_new = sum(c * c for c in e_new)
            better = moving & inside_new & (err_new <= (1 - t / 2) * err)  # NaN, overflowed, is never better
            z, e, s = (
                tuple(torch.where(better, n, a) for n, a in zip(*pair)) for pair in ((new, z), (e_new, e), (s_new, s))
            )
            err, inside, moving, t = torch.where(better, err_new, err), inside | better, moving & ~better, t / 2
            if not moving.any():
                break
        stuck |= moving
    return z, (err <= tol * tol) & inside


def undistort(x, y, k):
    """Where a pixel's ray meets the image plane z = 1 (OpenCV axes, y down), from where lens k put
    it, (x, y) = ((u - cx) / fx, (v - cy) / fy): the (x_u, y_u) that distort maps to (x, y), and
    whether it was found (newton's test: the residual within TOL epsilons of (x, y), where the lens is
    one to one), in float64 (float32 on MPS, which has none).

    radial-tangential: newton in (x_u, y_u), from (x, y), its step the 2x2 Jacobian's solve.
    fisheye: newton in theta for theta_d(theta) = r_d = |(x, y)|, from theta = r_d; then
    (x_u, y_u) = tan theta / r_d (x, y). A fisheye whose rays reach 90 degrees from the axis or beyond
    has none on the plane: such points are not found (rays are 1 deep along the axis, as near, far
    and NDC take t), and colmap.check_lens refuses the lens.

    The readers refuse lenses that fold their image (no unique inverse) or at which undistort does not
    converge on a grid over the whole image (colmap.check_lens), once a lens: the rays made from one
    (nerf_single.pixel_rays) do not test again, a batch at a time."""
    dtype = torch.float32 if x.device.type == "mps" else torch.float64
    k, xd, yd = k.to(x.device, dtype), x.to(dtype), y.to(dtype)
    tol = TOL * torch.finfo(dtype).eps * (1 + torch.hypot(xd, yd))
    if is_fisheye(k):
        rd = torch.hypot(xd, yd)

        def f(theta):
            theta_d, slope = equidistant(theta, k)
            return (theta_d - rd,), ((theta_d - rd) / slope,), (slope > 0) & (theta >= 0) & (theta < torch.pi / 2)

        (theta,), ok = newton(f, (rd,), tol)
        s = torch.where(rd > 0, torch.tan(theta) / rd, 1.0)
        xu, yu = xd * s, yd * s
    else:

        def f(xu, yu):
            x, y, (jxx, jxy, jyy) = radtan(xu, yu, k)
            ex, ey, det = x - xd, y - yd, jxx * jyy - jxy * jxy
            return (ex, ey), ((jyy * ex - jxy * ey) / det, (jxx * ey - jxy * ex) / det), det > 0

        (xu, yu), ok = newton(f, (xd, yd), tol)
    return xu.to(x.dtype), yu.to(y.dtype), ok

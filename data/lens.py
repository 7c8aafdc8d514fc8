"""Lens distortion as the rays see it: each pixel's ray undistorted where the rays are made
(nerf_single.pixel_rays), in torch on any device, not by resampling the images. The forward model,
and the numpy inverse the scene maker and the checks use, are data/colmap.py's distort / undistort.
"""

import torch


def undistort(x, y, k, iters=12):
    """Where a pixel's ray meets the image plane z = 1 (OpenCV axes, y down), from where the lens put it,
    (x, y) = ((u - cx) / fx, (v - cy) / fy): the radial-tangential model (OpenCV, COLMAP) with k = (k1,
    k2, p1, p2, k3) [..., 5] maps an undistorted (x_u, y_u), r^2 = x_u^2 + y_u^2, to

        x = x_u (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x_u y_u + p2 (r^2 + 2 x_u^2)
        y = y_u (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y_u^2) + 2 p2 x_u y_u

    inverted by Newton's method from (x_u, y_u) = (x, y) in float64 (float32 on MPS, which has none),
    each step halved where it would take the point further off (near a strong lens's fold, a full step
    overshoots); data/ refuses lenses that fold their image, so the inverse is unique."""
    dtype = torch.float32 if x.device.type == "mps" else torch.float64
    k1, k2, p1, p2, k3 = k.to(x.device, dtype).unbind(-1)
    xd, yd = x.to(dtype), y.to(dtype)

    def off(xu, yu):  # how far the lens puts (xu, yu) from (xd, yd), and its r^2 and radial factor
        r2 = xu * xu + yu * yu
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        ex = xu * radial + 2 * p1 * xu * yu + p2 * (r2 + 2 * xu * xu) - xd
        ey = yu * radial + p1 * (r2 + 2 * yu * yu) + 2 * p2 * xu * yu - yd
        return ex, ey, r2, radial

    xu, yu = xd, yd
    for _ in range(iters):
        ex, ey, r2, radial = off(xu, yu)
        dr = 2 * (k1 + r2 * (2 * k2 + 3 * r2 * k3))  # d radial / d r^2, times 2
        jxx = radial + xu * xu * dr + 2 * p1 * yu + 6 * p2 * xu
        jyy = radial + yu * yu * dr + 6 * p1 * yu + 2 * p2 * xu
        jxy = xu * yu * dr + 2 * p1 * xu + 2 * p2 * yu  # d x / d y_u = d y / d x_u
        det = jxx * jyy - jxy * jxy
        sx, sy = (jyy * ex - jxy * ey) / det, (jxx * ey - jxy * ex) / det
        for _ in range(4):
            nx, ny = off(xu - sx, yu - sy)[:2]
            worse = nx * nx + ny * ny > ex * ex + ey * ey
            sx, sy = torch.where(worse, sx / 2, sx), torch.where(worse, sy / 2, sy)
        xu, yu = xu - sx, yu - sy
    return xu.to(x.dtype), yu.to(y.dtype)

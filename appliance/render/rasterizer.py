"""Numba z-buffer rasterizer in OpenCV pixel space (CPU only).

Pipeline per view (all arrays, no Python loops over geometry):

1. :func:`project_vertices` -- world metres -> camera frame (``x_cam = R X + t``) ->
   distorted pixels, exactly the formula of :meth:`appliance.geometry.Camera.project`.
2. :func:`shade_vertices` -- Lambert (one fixed world light + ambient) on area-weighted
   vertex normals; a mesh's orientation comes from its signed volume, so either winding works.
3. :func:`setup_triangles` -- per face: drop degenerate / off-screen / NaN triangles, clip
   triangles crossing the near plane (in camera space, new vertices projected with the
   same distortion), and precompute screen-space barycentric plane equations.
   Faces are processed in parallel, one output slot per face (plus one for a clipped
   face's second triangle), so the result does not depend on the thread count.
4. :func:`rasterize` -- parallel over interleaved 8-row stripes (no write races, result
   independent of the thread count): pixel centres at integer coordinates (OpenCV), depth
   test on camera-frame z interpolated perspective-correctly (1/z is affine in screen
   space), writing depth, face id and perspective-correct barycentrics.
5. :func:`resolve_shaded` / :func:`resolve_instance` -- one pass over the pixels turns face
   ids into instance ids and interpolated vertex colours (deferred shading: each pixel is
   coloured once whatever the overdraw).

Triangles are straight in pixel space between distorted vertices: fine for the mild
distortion and small triangles of body meshes (sub-pixel error); big flat surfaces such
as the room are drawn per pixel instead (see :mod:`appliance.render.room`).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numba import njit, prange

#: LLVM fast-math flags: everything but "no NaNs / no infs" (NaN and inf are real data here:
#: invalid vertices, empty depth).
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}
#: Rows per stripe of the parallel rasterizer's interleaved row partition.
STRIPE_ROWS = 8
#: Fixed world light direction (unit vector, pointing *towards* the light) and weights.
LIGHT_DIRECTION = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])
AMBIENT = 0.38
DIFFUSE = 0.62


@njit(cache=True, error_model="numpy", fastmath=_FAST, parallel=True)
def project_vertices(verts, R, t, fx, fy, cx, cy, skew, dist, r2_limit, uv_out, cam_out, ok_out):
    """Project (n, 3) world points (metres) with distortion.

    Writes ``cam_out`` (n, 3) camera-frame metres, ``uv_out`` (n, 2) distorted pixels and
    ``ok_out`` (n,) = in front of the camera (z > 0) and within the radius where the
    distortion polynomial is valid (squared normalized radius <= ``r2_limit``).
    """
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    n = verts.shape[0]
    for i in prange(n):
        X = np.float64(verts[i, 0])
        Y = np.float64(verts[i, 1])
        Z = np.float64(verts[i, 2])
        xc = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
        yc = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
        zc = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
        cam_out[i, 0] = xc
        cam_out[i, 1] = yc
        cam_out[i, 2] = zc
        if zc > 1e-9:
            x = xc / zc
            y = yc / zc
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            uv_out[i, 0] = fx * xd + skew * yd + cx
            uv_out[i, 1] = fy * yd + cy
            ok_out[i] = r2 <= r2_limit
        else:
            uv_out[i, 0] = np.nan
            uv_out[i, 1] = np.nan
            ok_out[i] = False


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _distort_to_pixel(xc, yc, zc, fx, fy, cx, cy, skew, dist, r2_limit):
    x = xc / zc
    y = yc / zc
    r2 = x * x + y * y
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return fx * xd + skew * yd + cx, fy * yd + cy, r2 <= r2_limit


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def shade_vertices(verts, faces, colors, light, ambient, diffuse, out):
    """Lambert-shaded vertex colours (n, 3) float32 in [0, 255] for one mesh.

    Normals are area-weighted face normals summed per vertex, flipped if the mesh's
    signed volume is negative (inward winding). ``light`` is a unit world direction.
    """
    n = verts.shape[0]
    normals = np.zeros((n, 3))
    volume = 0.0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = np.float64(verts[a, 0]), np.float64(verts[a, 1]), np.float64(verts[a, 2])
        e1x, e1y, e1z = verts[b, 0] - ax, verts[b, 1] - ay, verts[b, 2] - az
        e2x, e2y, e2z = verts[c, 0] - ax, verts[c, 1] - ay, verts[c, 2] - az
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        volume += ax * nx + ay * ny + az * nz
        normals[a, 0] += nx
        normals[a, 1] += ny
        normals[a, 2] += nz
        normals[b, 0] += nx
        normals[b, 1] += ny
        normals[b, 2] += nz
        normals[c, 0] += nx
        normals[c, 1] += ny
        normals[c, 2] += nz
    sign = 1.0 if volume >= 0.0 else -1.0
    for v in range(n):
        nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        lam = 0.0
        if norm > 0.0:
            lam = sign * (nx * light[0] + ny * light[1] + nz * light[2]) / norm
            if lam < 0.0:
                lam = 0.0
        s = ambient + diffuse * lam
        for ch in range(3):
            val = colors[v, ch] * s
            out[v, ch] = val if val < 255.0 else 255.0


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _emit(x0, y0, x1, y1, x2, y2, w0, w1, w2, width, height, coef, wout, bbox, k):
    """Store one screen triangle in slot ``k`` as barycentric plane equations.

    Returns False (slot marked empty) if it is degenerate, NaN, or covers no pixel centre.
    """
    bbox[k, 0] = 1
    bbox[k, 1] = 0  # empty unless filled below
    minx = min(x0, x1, x2)
    maxx = max(x0, x1, x2)
    miny = min(y0, y1, y2)
    maxy = max(y0, y1, y2)
    if not (minx <= width - 1.0 and maxx >= 0.0 and miny <= height - 1.0 and maxy >= 0.0):
        return False  # off-screen or NaN
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    if not (abs(area) > 1e-12):
        return False  # degenerate
    xlo = np.int32(np.ceil(max(minx, 0.0)))
    xhi = np.int32(np.floor(min(maxx, width - 1.0)))
    ylo = np.int32(np.ceil(max(miny, 0.0)))
    yhi = np.int32(np.floor(min(maxy, height - 1.0)))
    if xlo > xhi or ylo > yhi:
        return False
    ia = 1.0 / area
    # l_i(x, y) = A_i x + B_i y + C_i is the edge function of the edge opposite vertex i
    coef[k, 0] = (y1 - y2) * ia
    coef[k, 1] = (x2 - x1) * ia
    coef[k, 2] = (x1 * y2 - x2 * y1) * ia
    coef[k, 3] = (y2 - y0) * ia
    coef[k, 4] = (x0 - x2) * ia
    coef[k, 5] = (x2 * y0 - x0 * y2) * ia
    coef[k, 6] = (y0 - y1) * ia
    coef[k, 7] = (x1 - x0) * ia
    coef[k, 8] = (x0 * y1 - x1 * y0) * ia
    wout[k, 0] = w0
    wout[k, 1] = w1
    wout[k, 2] = w2
    bbox[k, 0] = xlo
    bbox[k, 1] = xhi
    bbox[k, 2] = ylo
    bbox[k, 3] = yhi
    return True


@njit(cache=True, error_model="numpy", fastmath=_FAST, parallel=True)
def setup_triangles(faces, face_cull, uv, cam, ok, near, width, height, fx, fy, cx, cy, skew, dist, r2_limit,
                    coef, wout, bbox, attr_out, ident_out, parent_out):
    """Build the screen triangles of all F faces into 2 F slots; returns the slot count.

    ``face_cull`` (F,) int8: +1 / -1 drop the face when it faces away from the camera
    (its normal ``(B - A) x (C - A)``, times the sign, points away from the camera
    centre), 0 keep it whatever its facing.

    Face ``f`` uses slot ``f`` and, only when near-plane clipping splits it into two
    triangles, slot ``F + f``; unused slots are empty (``bbox[k, 0] > bbox[k, 1]``).
    ``attr_out`` holds, per slot, the barycentric coordinates (w.r.t. the parent face)
    of its three vertices, row-major 3 x 3, and ``ident_out`` marks slots whose
    attributes are the identity (unclipped faces). Output arrays need 2 F rows.
    """
    nf = faces.shape[0]
    for f in prange(nf):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        parent_out[f] = f
        parent_out[nf + f] = f
        ident_out[f] = True
        ident_out[nf + f] = False
        bbox[nf + f, 0] = 1
        bbox[nf + f, 1] = 0
        cull = face_cull[f]
        if cull != 0:
            e1x, e1y, e1z = cam[b, 0] - cam[a, 0], cam[b, 1] - cam[a, 1], cam[b, 2] - cam[a, 2]
            e2x, e2y, e2z = cam[c, 0] - cam[a, 0], cam[c, 1] - cam[a, 1], cam[c, 2] - cam[a, 2]
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            facing = -(nx * cam[a, 0] + ny * cam[a, 1] + nz * cam[a, 2])
            if cull * facing <= 0.0:
                bbox[f, 0] = 1
                bbox[f, 1] = 0
                continue
        za, zb, zc = cam[a, 2], cam[b, 2], cam[c, 2]
        if za >= near and zb >= near and zc >= near:
            if ok[a] and ok[b] and ok[c]:
                _emit(uv[a, 0], uv[a, 1], uv[b, 0], uv[b, 1], uv[c, 0], uv[c, 1],
                      1.0 / za, 1.0 / zb, 1.0 / zc, width, height, coef, wout, bbox, f)
            else:
                bbox[f, 0] = 1
                bbox[f, 1] = 0
            continue
        bbox[f, 0] = 1
        bbox[f, 1] = 0
        if (za < near and zb < near and zc < near) or not (np.isfinite(za) and np.isfinite(zb) and np.isfinite(zc)):
            continue
        # Sutherland-Hodgman against z >= near, carrying barycentrics of the parent face (rare path)
        idx = np.empty(3, np.int64)
        idx[0] = a
        idx[1] = b
        idx[2] = c
        poly_cam = np.empty((4, 3))
        poly_bary = np.zeros((4, 3))
        npoly = 0
        for i in range(3):
            j = (i + 1) % 3
            pi, pj = idx[i], idx[j]
            zi, zj = cam[pi, 2], cam[pj, 2]
            if zi >= near:
                for q in range(3):
                    poly_cam[npoly, q] = cam[pi, q]
                poly_bary[npoly, i] = 1.0
                npoly += 1
            if (zi >= near) != (zj >= near):
                s = (near - zi) / (zj - zi)
                for q in range(3):
                    poly_cam[npoly, q] = cam[pi, q] + s * (cam[pj, q] - cam[pi, q])
                poly_cam[npoly, 2] = near
                poly_bary[npoly, i] = 1.0 - s
                poly_bary[npoly, j] = s
                npoly += 1
        pu = np.empty(4)
        pv = np.empty(4)
        pok = np.empty(4, np.bool_)
        for p in range(npoly):
            u_p, v_p, ok_p = _distort_to_pixel(poly_cam[p, 0], poly_cam[p, 1], poly_cam[p, 2],
                                               fx, fy, cx, cy, skew, dist, r2_limit)
            pu[p] = u_p
            pv[p] = v_p
            pok[p] = ok_p
        for tri in range(npoly - 2):  # fan: (0, tri + 1, tri + 2)
            k = f + nf * min(tri, 1)
            p1, p2 = tri + 1, tri + 2
            if not (pok[0] and pok[p1] and pok[p2]):
                continue
            if _emit(pu[0], pv[0], pu[p1], pv[p1], pu[p2], pv[p2],
                     1.0 / poly_cam[0, 2], 1.0 / poly_cam[p1, 2], 1.0 / poly_cam[p2, 2],
                     width, height, coef, wout, bbox, k):
                ident_out[k] = False
                for q in range(3):
                    attr_out[k, q] = poly_bary[0, q]
                    attr_out[k, 3 + q] = poly_bary[p1, q]
                    attr_out[k, 6 + q] = poly_bary[p2, q]
    return 2 * nf


#: Edge-function tolerance: pixel centres this close outside an edge count as inside,
#: so shared edges leave no cracks.
EDGE_EPS = 1e-7


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _edge_span(A, inv_A, r, xs, xe):
    """Clip the span [xs, xe] (floats) to ``A x + r >= 0`` (``inv_A`` = 1 / A); returns (xs, xe)."""
    if A > 0.0:
        bound = np.ceil(-r * inv_A)
        if bound > xs:
            xs = bound
    elif A < 0.0:
        bound = np.floor(-r * inv_A)
        if bound < xe:
            xe = bound
    elif r < 0.0:
        xe = xs - 1.0
    return xs, xe


@njit(cache=True, error_model="numpy", fastmath=_FAST, parallel=True)
def rasterize(ntri, coef, wv, bbox, attr, ident, parent, near, nthreads, depth, face_id, bary):
    """Z-buffer the first ``ntri`` setup triangles into ``depth`` / ``face_id`` / ``bary``.

    ``depth`` (H, W) float32 camera-frame z in metres is both the input (e.g. the room)
    and the output; ``face_id`` (H, W) int32 gets the parent face index (-1 = untouched);
    ``bary`` (H, W, 2) float32 the perspective-correct barycentrics of the first two
    parent-face vertices. Thread ``k`` owns the rows whose stripe index
    ``(y // STRIPE_ROWS) % nthreads == k``.
    """
    for k in prange(nthreads):
        for tr in range(ntri):
            x_lo = bbox[tr, 0]
            x_hi = bbox[tr, 1]
            if x_lo > x_hi:
                continue  # empty slot
            y_lo = bbox[tr, 2]
            y_hi = bbox[tr, 3]
            # first owned row >= y_lo
            stripe = y_lo // STRIPE_ROWS
            off = (k - stripe % nthreads) % nthreads
            if off != 0:
                y = (stripe + off) * STRIPE_ROWS
            else:
                y = y_lo
            if y > y_hi:
                continue
            A0, B0, C0 = coef[tr, 0], coef[tr, 1], coef[tr, 2]
            A1, B1, C1 = coef[tr, 3], coef[tr, 4], coef[tr, 5]
            A2, B2, C2 = coef[tr, 6], coef[tr, 7], coef[tr, 8]
            w0, w1, w2 = wv[tr, 0], wv[tr, 1], wv[tr, 2]
            iA0 = 1.0 / A0 if A0 != 0.0 else 0.0
            iA1 = 1.0 / A1 if A1 != 0.0 else 0.0
            iA2 = 1.0 / A2 if A2 != 0.0 else 0.0
            is_ident = ident[tr]
            f = parent[tr]
            while y <= y_hi:
                # the row's covered span, solved from the three edge functions (no per-pixel
                # inside test): l_i(x) = A_i x + r_i >= -EDGE_EPS
                r0 = B0 * y + C0
                r1 = B1 * y + C1
                r2 = B2 * y + C2
                xs = float(x_lo)
                xe = float(x_hi)
                xs, xe = _edge_span(A0, iA0, r0 + EDGE_EPS, xs, xe)
                xs, xe = _edge_span(A1, iA1, r1 + EDGE_EPS, xs, xe)
                xs, xe = _edge_span(A2, iA2, r2 + EDGE_EPS, xs, xe)
                for x in range(int(xs), int(xe) + 1):
                    l0 = A0 * x + r0
                    l1 = A1 * x + r1
                    l2 = A2 * x + r2
                    w = l0 * w0 + l1 * w1 + l2 * w2
                    if not (w > 0.0):
                        continue
                    z = 1.0 / w
                    if z < depth[y, x] and z >= near * 0.999:
                        depth[y, x] = z
                        face_id[y, x] = f
                        p0 = l0 * w0 * z
                        p1 = l1 * w1 * z
                        if is_ident:
                            bary[y, x, 0] = p0
                            bary[y, x, 1] = p1
                        else:
                            p2 = l2 * w2 * z
                            bary[y, x, 0] = p0 * attr[tr, 0] + p1 * attr[tr, 3] + p2 * attr[tr, 6]
                            bary[y, x, 1] = p0 * attr[tr, 1] + p1 * attr[tr, 4] + p2 * attr[tr, 7]
                y += 1
                if y % STRIPE_ROWS == 0:
                    y += (nthreads - 1) * STRIPE_ROWS


@njit(cache=True, error_model="numpy", fastmath=_FAST, parallel=True)
def resolve_shaded(face_id, bary, faces, shaded, face_instance, rect, rgb, instance):
    """Write instance ids and interpolated shaded colours where a face was drawn.

    Only pixels inside ``rect`` = (x_lo, x_hi, y_lo, y_hi) (inclusive) are visited.
    """
    for y in prange(rect[2], rect[3] + 1):
        for x in range(rect[0], rect[1] + 1):
            f = face_id[y, x]
            if f < 0:
                continue
            instance[y, x] = face_instance[f]
            b0 = bary[y, x, 0]
            b1 = bary[y, x, 1]
            b2 = 1.0 - b0 - b1
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            for ch in range(3):
                val = b0 * shaded[a, ch] + b1 * shaded[b, ch] + b2 * shaded[c, ch] + 0.5
                if val < 0.0:
                    val = 0.0
                elif val > 255.0:
                    val = 255.0
                rgb[y, x, ch] = np.uint8(val)


@njit(cache=True, error_model="numpy", fastmath=_FAST, parallel=True)
def resolve_instance(face_id, face_instance, rect, instance):
    """Write instance ids where a face was drawn (no shading), inside ``rect``."""
    for y in prange(rect[2], rect[3] + 1):
        for x in range(rect[0], rect[1] + 1):
            f = face_id[y, x]
            if f >= 0:
                instance[y, x] = face_instance[f]


@njit(cache=True, error_model="numpy")
def covered_rect(ntri, bbox):
    """Union (x_lo, x_hi, y_lo, y_hi) of the non-empty slots' boxes; x_lo > x_hi if none."""
    x_lo, x_hi, y_lo, y_hi = 1 << 30, -1, 1 << 30, -1
    for k in range(ntri):
        if bbox[k, 0] > bbox[k, 1]:
            continue
        x_lo = min(x_lo, bbox[k, 0])
        x_hi = max(x_hi, bbox[k, 1])
        y_lo = min(y_lo, bbox[k, 2])
        y_hi = max(y_hi, bbox[k, 3])
    out = np.empty(4, np.int64)
    out[0] = x_lo
    out[1] = x_hi
    out[2] = y_lo
    out[3] = y_hi
    return out


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def signed_volume(verts, faces):
    """Signed volume (m^3) enclosed by a mesh; positive for outward winding."""
    vol = 0.0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = np.float64(verts[a, 0]), np.float64(verts[a, 1]), np.float64(verts[a, 2])
        bx, by, bz = np.float64(verts[b, 0]), np.float64(verts[b, 1]), np.float64(verts[b, 2])
        cx, cy, cz = np.float64(verts[c, 0]), np.float64(verts[c, 1]), np.float64(verts[c, 2])
        vol += ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    return vol / 6.0


@njit(cache=True, error_model="numpy")
def is_closed_oriented(faces, num_vertices):
    """True if every directed edge occurs exactly once and so does its reverse.

    That is a closed, consistently wound surface, on which back faces are always hidden
    by front faces, so they may be culled.
    """
    nf = faces.shape[0]
    if nf == 0:
        return False
    codes = np.empty(3 * nf, np.int64)
    for f in range(nf):
        for i in range(3):
            a = np.int64(faces[f, i])
            b = np.int64(faces[f, (i + 1) % 3])
            if a == b:
                return False
            codes[3 * f + i] = a * num_vertices + b
    codes.sort()
    for k in range(1, codes.size):
        if codes[k] == codes[k - 1]:
            return False
    for k in range(codes.size):
        a = codes[k] // num_vertices
        b = codes[k] % num_vertices
        rev = b * num_vertices + a
        j = np.searchsorted(codes, rev)
        if j >= codes.size or codes[j] != rev:
            return False
    return True


def distortion_r2_limit(dist: np.ndarray, width: int, height: int, K: np.ndarray) -> float:
    """Largest squared normalized radius at which the camera's distortion is trusted.

    The smaller of (a) 90 % of the first radius where the radial polynomial
    ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` stops increasing and (b) twice the image-corner
    radius; ``inf`` without distortion. Vertices beyond it are treated as invalid (their
    triangles are dropped), so the polynomial's fold-back never paints garbage.
    """
    if not np.any(np.asarray(dist) != 0.0):
        return float("inf")
    k1, k2, _, _, k3 = (float(v) for v in dist)
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], float)
    xy = (corners - K[:2, 2]) / np.diag(K)[:2]
    r_corner = float(np.sqrt((xy ** 2).sum(1)).max())
    r = np.linspace(1e-4, 4.0 * r_corner, 4000)
    r2 = r * r
    slope = 1 + 3 * k1 * r2 + 5 * k2 * r2 ** 2 + 7 * k3 * r2 ** 3
    bad = np.nonzero(slope <= 0)[0]
    r_mono = float(r[bad[0]]) * 0.9 if bad.size else np.inf
    r_lim = min(r_mono, 2.0 * r_corner)
    return r_lim * r_lim


def num_threads() -> int:
    """Threads numba will use for the parallel kernels."""
    return int(nb.get_num_threads())

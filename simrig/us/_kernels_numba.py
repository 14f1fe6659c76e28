"""The numba kernels of :mod:`simrig.us.kernels` (imported on first use: numba takes a while to load)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit


def _jit(fn: Any) -> Any:
    # No fastmath: no reassociation or fused multiply-add, so the numpy path's rounding.
    return njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn)


_U32 = np.uint64(0xFFFFFFFF)
_P0 = np.uint64(0x9E3779B1)
_P1 = np.uint64(0x85EBCA77)
_P2 = np.uint64(0xC2B2AE3D)
_M1 = np.uint64(0x2C1B3C6D)
_M2 = np.uint64(0x297A2D39)


@_jit
def _hash32(ix: np.uint64, iy: np.uint64, iz: np.uint64, seed32: np.uint64) -> np.uint64:  # pragma: no cover
    """:func:`simrig.us.speckle._hash32` of one point, in uint64 masked to 32 bits."""
    h = (ix * _P0) & _U32
    h ^= (iy * _P1) & _U32
    h ^= (iz * _P2) & _U32
    h ^= seed32
    h ^= h >> np.uint64(15)
    h = (h * _M1) & _U32
    h ^= h >> np.uint64(12)
    h = (h * _M2) & _U32
    h ^= h >> np.uint64(15)
    return h


@_jit
def _cell(coord: np.float32, inv: np.float32, offset: np.float32) -> np.uint64:  # pragma: no cover
    """The lattice index of ``coord`` as the numpy path takes it: ``int32(coord * inv + 2**16)``
    seen as uint32."""
    scaled = coord * inv
    scaled += offset
    return np.uint64(np.int64(np.int32(scaled)) & np.int64(0xFFFFFFFF))


@_jit
def display_points(  # pragma: no cover - compiled; checked against the numpy path by the tests
    steps: np.ndarray,  # float32 (n_phys,): physical path below the face per physical sample
    gel32: np.ndarray,  # float32 (lines,)
    sup32: np.ndarray,  # float32 (lines,)
    ind32: np.ndarray,  # float32 (lines,)
    lab_s: np.ndarray,  # int8 (lines, n_und): undeformed tissue along each line
    gel_label: int,
    inv_du32: np.float32,
    du: float,
    slowness_fixed: np.ndarray,  # int64 per label
    tof_bits: int,
    bias: int,  # 2**tof_bits - 1 - round(1e-9 * 2**tof_bits): arrival rounded up, less 1e-9 samples
    scale_tof: float,  # 2**-tof_bits
    speed_ratio: np.ndarray,  # float64 per label
    gap: np.ndarray,  # float64 (lines,)
    o32: np.ndarray,  # float32 (lines, 3)
    u32: np.ndarray,  # float32 (lines, 3)
    labels: np.ndarray,  # out int8 (lines, n_samples)
    x: np.ndarray,  # out float32 (lines, n_samples): undeformed tissue coordinate shown ...
    y: np.ndarray,  # out float32
    z: np.ndarray,  # out float32
    keep: np.ndarray,  # out bool (lines, n_samples): ... and whether it is below the skin
    wave: np.ndarray,  # out float32 (lines, n_samples): the fibres' waviness phase (speckle._fascicle_bucket)
) -> None:
    """:func:`simrig.us.properties._display_block` up to the scatter, for every line: the tissue
    shown at each display sample and the undeformed point it comes from."""
    n_lines, n_samples = labels.shape
    n_phys = steps.size
    n_und = lab_s.shape[1]
    wave_k = np.float32(2.0 * np.pi / 0.023)
    f140 = np.float32(140.0)
    lab_r = np.empty(n_phys, dtype=np.int8)
    arrival = np.empty(n_phys, dtype=np.int64)
    bins = np.empty(n_phys, dtype=np.int64)
    for line in range(n_lines):
        sup = sup32[line]
        ind = ind32[line]
        gel = gel32[line]
        knee = sup - ind
        ratio = sup / knee
        # Physical path -> undeformed sample -> tissue; time of flight as an integer prefix sum.
        acc = np.int64(0)
        for j in range(n_phys):
            t = steps[j] - gel
            s = t * ratio if t < knee else t + ind
            if s < np.float32(0.0):
                lab = np.int8(gel_label)
            else:
                k = np.int64(np.float32(np.floor(s * inv_du32)))
                # The caller looks up one sample more than the deepest it computes; the clamp
                # only keeps a rounding surprise inside the array.
                lab = lab_s[line, k if k < n_und else n_und - 1]
            lab_r[j] = lab
            arrival[j] = acc
            b = (acc + bias) >> np.int64(tof_bits)
            bins[j] = b if b < n_samples else n_samples
            acc += slowness_fixed[lab]
        o_x, o_y, o_z = o32[line, 0], o32[line, 1], o32[line, 2]
        u_x, u_y, u_z = u32[line, 0], u32[line, 1], u32[line, 2]
        g = gap[line]
        j = 0
        for i in range(n_samples):
            # The last physical sample arriving by display sample i (bins are non-decreasing).
            while j + 1 < n_phys and bins[j + 1] <= i:
                j += 1
            lab = lab_r[j]
            labels[line, i] = lab
            frac = arrival[j] * scale_tof
            frac = float(i) - frac
            frac *= speed_ratio[lab]
            frac += float(j)
            frac *= du
            t_phys = np.float32(frac)
            t_phys -= gel
            s = t_phys * ratio if t_phys < knee else t_phys + ind
            d32 = np.float32(g + np.float64(s))
            xv = o_x + d32 * u_x
            yv = o_y + d32 * u_y
            x[line, i] = xv
            y[line, i] = yv
            z[line, i] = o_z + d32 * u_z
            keep[line, i] = t_phys >= np.float32(0.0)
            phase = yv * wave_k
            phase += xv * f140
            wave[line, i] = phase


@_jit
def speckle_points(  # pragma: no cover - compiled; checked against the numpy path by the tests
    x: np.ndarray,  # float32 (lines, n)
    y: np.ndarray,  # float32 (lines, n)
    z: np.ndarray,  # float32 (lines, n)
    labels: np.ndarray,  # int8 (lines, n)
    keep: np.ndarray,  # bool (lines, n): scatter only here
    occupancy: np.ndarray,  # uint32 per label
    inv_cell: np.ndarray,  # float32 (3, labels)
    speckle_table: np.ndarray,  # complex64 (2**16,)
    seed32: np.uint64,
    fascicle: bool,
    sin_wave: np.ndarray,  # float32 (lines, n): sin of the fibres' waviness phase (numpy's sin)
    striated_inv: np.ndarray,  # float32 per label: 1 / fascicle cell
    amp_table: np.ndarray,  # float32 (labels, 256) if fascicle, else strength (labels, 1)
    fseed32: np.uint64,
    speckle: np.ndarray,  # out complex64 (lines, n)
) -> None:
    """:func:`simrig.us.speckle._speckle` (with ``keep``) for every sample of a frame."""
    n_lines, n = labels.shape
    offset = np.float32(65536.0)
    f4e4 = np.float32(4e-4)
    f007 = np.float32(0.07)
    for line in range(n_lines):
        for i in range(n):
            lab = labels[line, i]
            xv, yv, zv = x[line, i], y[line, i], z[line, i]
            h = _hash32(
                _cell(xv, inv_cell[0, lab], offset), _cell(yv, inv_cell[1, lab], offset),
                _cell(zv, inv_cell[2, lab], offset), seed32,
            )
            value = speckle_table[h >> np.uint64(16)]
            occupied = (h & np.uint64(0xFFFF)) < np.uint64(occupancy[lab]) and keep[line, i]
            if fascicle:
                inv_f = striated_inv[lab]
                wave = sin_wave[line, i] * f4e4
                wave += zv
                wave += f007 * yv
                column = xv * inv_f
                column += offset
                column = np.float32(np.floor(column))
                golden = column * np.float32(0.618034)
                stagger = golden - np.float32(np.floor(golden))
                wave *= inv_f
                wave += offset
                wave += stagger
                fz = np.uint64(np.int64(np.int32(wave)) & np.int64(0xFFFFFFFF))
                fx = np.uint64(np.int64(np.int32(column)) & np.int64(0xFFFFFFFF))
                bucket = _hash32(fx, np.uint64(0), fz, fseed32) >> np.uint64(24)
                amp = amp_table[lab, bucket]
            else:
                amp = amp_table[lab, 0]
            if not occupied:
                amp = np.float32(0.0)
            # numpy's complex64 times float32: (a + bi)(c + 0i), signs of zeros included.
            a, b = value.real, value.imag
            zero = np.float32(0.0)
            speckle[line, i] = np.complex64(complex(a * amp - b * zero, a * zero + b * amp))


@_jit
def echo_loss_exponent(  # pragma: no cover - compiled; checked against the numpy path by the tests
    labels: np.ndarray,  # int8 (lines, n)
    n_tissues: int,
    gel_label: int,
    pair_step_fixed: np.ndarray,  # int64 per pair
    loss_unit: np.float32,  # 2**-_LOSS_BITS
    exponent: np.ndarray,  # out float32 (lines, n): the log of the loss to reach each sample
) -> None:
    """The exact fixed-point sum of the losses above each sample, in nepers (float32).  Its
    ``exp`` is left to numpy, whose float32 ``exp`` is not the C library's to the last bit."""
    n_lines, n = labels.shape
    for line in range(n_lines):
        above = np.int64(0)
        prev = np.int64(gel_label)
        for i in range(n):
            cur = np.int64(labels[line, i])
            loss = np.float32(above)
            loss *= loss_unit
            exponent[line, i] = loss
            above += pair_step_fixed[prev * n_tissues + cur]
            prev = cur


@_jit
def echo_frame(  # pragma: no cover - compiled; checked against the numpy path by the tests
    labels: np.ndarray,  # int8 (lines, n)
    speckle: np.ndarray,  # complex64 (lines, n)
    first: np.ndarray,  # int64 (lines,)
    weights: np.ndarray,  # float32 (lines,)
    n_tissues: int,
    gel_label: int,
    pair_rho_t: np.ndarray,  # complex64 per pair
    spec_loss: np.ndarray,  # float32 (lines, n): exp of echo_loss_exponent
    scatter_scale: np.ndarray,  # float32 (n,)
    echo: np.ndarray,  # out complex64 (lines, n)
    spec: np.ndarray,  # out float32 (lines, n)
    scale: np.ndarray,  # out float32 (lines, n)
) -> None:
    """:func:`simrig.us.echo._echo_block` for every line given the loss: the echo before
    reverberation, its specular part, and the scatter factor that the side slices read."""
    n_lines, n = labels.shape
    for line in range(n_lines):
        prev = np.int64(gel_label)
        fb = first[line]
        for i in range(n):
            cur = np.int64(labels[line, i])
            rt = pair_rho_t[prev * n_tissues + cur]
            prev = cur
            loss = spec_loss[line, i]
            sp = rt.real * loss
            if i == fb:
                sp *= weights[line]
            sc = rt.imag * loss
            sc *= scatter_scale[i]
            spec[line, i] = sp
            scale[line, i] = sc
            v = speckle[line, i]
            re = v.real * sc
            re += sp
            echo[line, i] = np.complex64(complex(re, v.imag * sc))


@_jit
def strongest_reflector(spec: np.ndarray, k_min: int, out: np.ndarray) -> None:  # pragma: no cover
    """Per line, the first sample at or below ``k_min`` of the largest ``|spec|`` (numpy's argmax)."""
    n_lines, n = spec.shape
    for line in range(n_lines):
        best = -np.inf
        at = k_min
        for i in range(k_min, n):
            v = abs(spec[line, i])
            if v > best:
                best = v
                at = i
        out[line] = at


@_jit
def add_reverberation(  # pragma: no cover - compiled; checked against the numpy path by the tests
    echo: np.ndarray,  # complex64 (lines, n), updated
    spec: np.ndarray,  # float32 (lines, n)
    strongest: np.ndarray,  # int64 (lines,)
    gains: np.ndarray,  # float32 (orders, lines): (reflection * a_b) ** order, from numpy
    k_win: int,
) -> None:
    """:func:`simrig.us.echo._add_reverberation` given the strongest reflector and the gains:
    the orders summed first per target sample, then added to the echo's real part."""
    n_lines, n = spec.shape
    n_orders = gains.shape[0]
    buf = np.zeros(n, dtype=np.float32)
    hit = np.zeros(n, dtype=np.bool_)
    for line in range(n_lines):
        s0 = strongest[line]
        for order in range(1, n_orders + 1):
            g = gains[order - 1, line]
            for w in range(-k_win, k_win + 1):
                src = s0 + w
                dst = src + order * s0
                if src < 0 or src >= n or dst >= n:
                    continue
                buf[dst] = buf[dst] + spec[line, src] * g
                hit[dst] = True
        for i in range(n):
            if hit[i]:
                v = echo[line, i]
                re = v.real
                re += buf[i]
                echo[line, i] = np.complex64(complex(re, v.imag))
                buf[i] = np.float32(0.0)
                hit[i] = False


@_jit
def line_points(  # pragma: no cover - compiled; checked against the numpy path by the tests
    lines: np.ndarray,  # int64 (m,): which lines
    depths: np.ndarray,  # int64 (k,): which depths
    gap: np.ndarray,  # float64 (n_lines,)
    centres: np.ndarray,  # float64 (n_depths,)
    o32: np.ndarray,  # float32 (n_lines, 3)
    u32: np.ndarray,  # float32 (n_lines, 3)
    x: np.ndarray,  # out float32 (m, k)
    y: np.ndarray,
    z: np.ndarray,
) -> None:
    """:func:`simrig.us.geometry._points` of ``gap + centre`` on a grid of lines and depths."""
    for a in range(lines.size):
        li = lines[a]
        g = gap[li]
        for b in range(depths.size):
            d32 = np.float32(g + centres[depths[b]])
            x[a, b] = o32[li, 0] + d32 * u32[li, 0]
            y[a, b] = o32[li, 1] + d32 * u32[li, 1]
            z[a, b] = o32[li, 2] + d32 * u32[li, 2]


@_jit
def refine_cells(  # pragma: no cover - compiled; checked against the numpy path by the tests
    coarse: np.ndarray,  # int8 (ml, md): labels on every second line and depth
    gap: np.ndarray,  # float64 (n_lines,)
    centres: np.ndarray,  # float64 (n_depths,)
    o32: np.ndarray,  # float32 (n_lines, 3)
    u32: np.ndarray,  # float32 (n_lines, 3)
    out: np.ndarray,  # out int8 (n_lines, n_depths): the coarse label of each cell
    fl: np.ndarray,  # out int64 (capacity,): lines of the samples still to look up ...
    fd: np.ndarray,  # ... their depths
    x: np.ndarray,  # out float32 (capacity,): and their points
    y: np.ndarray,
    z: np.ndarray,
) -> int:
    """The fill and the list of samples to look up of :func:`simrig.us.properties.grid_labels`,
    in its order (cells row by row, then the cell's samples); returns how many."""
    ml, md = coarse.shape
    n_lines, n_depths = out.shape
    for i in range(n_lines):
        for j in range(n_depths):
            out[i, j] = coarse[i // 2, j // 2]
    count = 0
    for ci in range(ml):
        for cj in range(md):
            c = coarse[ci, cj]
            inner = ci < ml - 1 and cj < md - 1
            if inner and coarse[ci + 1, cj] == c and coarse[ci, cj + 1] == c and coarse[ci + 1, cj + 1] == c:
                continue  # a uniform cell: filled with its corner's tissue
            for corner in range(1, 4):  # (0, 1), (1, 0), (1, 1): (0, 0) is the coarse sample itself
                li = 2 * ci + corner // 2
                di = 2 * cj + corner % 2
                if li >= n_lines or di >= n_depths:
                    continue
                fl[count] = li
                fd[count] = di
                d32 = np.float32(gap[li] + centres[di])
                x[count] = o32[li, 0] + d32 * u32[li, 0]
                y[count] = o32[li, 1] + d32 * u32[li, 1]
                z[count] = o32[li, 2] + d32 * u32[li, 2]
                count += 1
    return count


@_jit
def _times_real(a: np.complex64, f: np.float32) -> tuple[np.float32, np.float32]:  # pragma: no cover
    """numpy's complex64 times float32: ``(a)(f + 0i)``, signs of zeros included."""
    zero = np.float32(0.0)
    return a.real * f - a.imag * zero, a.real * zero + a.imag * f


@_jit
def side_exponent(  # pragma: no cover - compiled; checked against the numpy path by the tests
    r0k: np.ndarray, atten: np.ndarray, out: np.ndarray
) -> None:
    """``-atten * max(i - (r0 - 1), 0)`` per mixed line (float32), whose ``exp`` numpy takes."""
    k, n = out.shape
    for a in range(k):
        start = np.float32(r0k[a] - 1)
        neg = -atten[a]
        for i in range(n):
            below = np.float32(i) - start
            if below < np.float32(0.0):
                below = np.float32(0.0)
            out[a, i] = neg * below


@_jit
def mix_side_slices(  # pragma: no cover - compiled; checked against the numpy path by the tests
    echo: np.ndarray,  # complex64 (lines, n), updated on ``lines``
    spec: np.ndarray,  # float32 (lines, n), updated on ``lines``
    speckle: np.ndarray,  # complex64 (lines, n)
    labels: np.ndarray,  # int8 (lines, n)
    lines: np.ndarray,  # int64 (k,): the lines where a side slice meets bone elsewhere
    r0k: np.ndarray,  # int64 (k,): the centre slice's bone row (n: none)
    rk: np.ndarray,  # int64 (2, k): the side slices' bone rows
    dk: np.ndarray,  # bool (2, k): whether each side slice differs from the centre
    decay: np.ndarray,  # float32 (k, n): exp of side_exponent
    ratio: np.ndarray,  # float32 (k,): scatter factor above the bone / the PSF's there
    scatter_scale: np.ndarray,  # float32 (n,)
    loss_at: np.ndarray,  # float32 (2, k)
    rho_to_bone: np.ndarray,  # float32 per label
    w_near: np.ndarray,  # float32 (k,): incidence weight of the nearest line with bone
    centre_w: np.float32,
    side_w: np.float32,
) -> None:
    """:func:`simrig.us.elevation.mix_side_slices` on its lines, operation for operation."""
    n = echo.shape[1]
    row_re = np.empty(n, dtype=np.float32)
    row_im = np.empty(n, dtype=np.float32)
    row_spec = np.empty(n, dtype=np.float32)
    zero = np.float32(0.0)
    for a in range(lines.size):
        line = lines[a]
        r0 = r0k[a]
        agree = np.float32((not dk[0, a]) + (not dk[1, a]))
        c = side_w * agree
        c = centre_w + c
        for i in range(n):
            base = echo[line, i]
            if i < r0:
                t_re, t_im = base.real, base.imag
            else:
                f = decay[a, i] * ratio[a]
                f *= scatter_scale[i]
                t_re, t_im = _times_real(speckle[line, i], f)
            m = zero
            for j in range(2):
                m += side_w if dk[j, a] and i < rk[j, a] else zero
            e_re, e_im = _times_real(base, c)
            tm_re = t_re * m - t_im * zero
            tm_im = t_re * zero + t_im * m
            row_re[i] = e_re + tm_re
            row_im[i] = e_im + tm_im
            row_spec[i] = spec[line, i] * c
        for j in range(2):
            rr = rk[j, a]
            if not dk[j, a] or rr >= n:
                continue
            q = min(rr, r0) - 1
            q = 0 if q < 0 else (n - 1 if q > n - 1 else q)
            spike = side_w * rho_to_bone[labels[line, q]]
            spike *= loss_at[j, a]
            spike *= w_near[a]
            row_re[rr] += spike
            row_im[rr] += zero
            row_spec[rr] += spike
        for i in range(n):
            echo[line, i] = np.complex64(complex(row_re[i], row_im[i]))
            spec[line, i] = row_spec[i]


@_jit
def add_noise(  # pragma: no cover - compiled; checked against the numpy path by the tests
    iq: np.ndarray,  # complex64 (lines, n), updated on the coupled lines
    log_term: np.ndarray,  # float32 (lines, n): log1p(-u) (numpy's)
    neg_var: np.ndarray,  # float32 (n,): -(level ** 2)
    cos_p: np.ndarray,  # float32 (lines, n): cos of the phase (numpy's)
    sin_p: np.ndarray,  # float32 (lines, n): sin of the phase (numpy's)
    coupled: np.ndarray,  # bool (lines,)
) -> None:
    """The arithmetic of :func:`simrig.us.display._add_electronic_noise` (Box-Muller radius,
    both components added) given numpy's transcendental functions."""
    n_lines, n = iq.shape
    for line in range(n_lines):
        if not coupled[line]:
            continue
        for i in range(n):
            r = log_term[line, i] * neg_var[i]
            r = np.float32(np.sqrt(r))
            v = iq[line, i]
            re = v.real + cos_p[line, i] * r
            im = v.imag + sin_p[line, i] * r
            iq[line, i] = np.complex64(complex(re, im))

"""The DKA plan of :func:`flexjax.online.dka.dka_plan`, compiled by Numba for one host call.

Why a second compilation of the same closed form: a JAX call has a fixed dispatch cost on the
host (an AOT-compiled XLA program that only adds 1 takes 6-9 us at p50 and 25-45 us at p99 on a
2-core machine), which is most of a DKA replan's latency. A Numba function called from Python
costs well under a microsecond, so the plan's own arithmetic (about 300 flops per joint) sets
the latency. The JAX function stays the reference: it is traceable, batched and differentiable,
and ``tests/test_dka.py`` checks that both give the same plan (to 1e-12) on random feasible and
infeasible inputs.

The kernel takes the packed ``(6, n)`` input [t_sd0, T, pos0, vel0, acc0, target] and writes the
packed ``(31, n)`` output of ``dka._PACKED_FIELDS``; every step mirrors ``dka_plan``'s, with the
same constants (``dka._DEC_GAIN``, ``dka._DEC_POWERS``), so the two agree to rounding.
"""

from __future__ import annotations

import functools

import numpy as np


@functools.cache
def host_kernel():
    """The jitted kernel ``(inputs (6, n), k_v, k_t1, k_t2, min_time, min_speed) -> (31, n)``.

    The gains, powers and output rows are ``dka``'s own constants (``_DEC_GAIN``,
    ``_DEC_POWERS``, ``_PACKED_FIELDS``), baked in at the first call. Numba is imported here, so
    ``import flexjax`` does not pay for it.
    """
    import numba

    from flexjax.online import dka

    gain_arr = np.asarray(dka._DEC_GAIN, dtype=np.float64)  # (6, 14)
    powers_arr = np.asarray(dka._DEC_POWERS, dtype=np.int64)  # (14,)
    tau2, tau3 = dka._TAU2, dka._TAU3
    n_rows = dka._PACKED_ROWS
    row, start = {}, 0  # first output row of each field
    for name, width in dka._PACKED_FIELDS:
        row[name] = start
        start += width
    r_sd0, r_sd2, r_sd3, r_lvk0, r_a0, r_end = (
        row[k] for k in ("t_sd0", "t_sd2", "t_sd3", "t_lvk0", "t_a0", "t_end"))
    r_dec, r_pos_lvk0, r_vel_low, r_acc = (
        row[k] for k in ("dec_coef", "pos_lvk0", "vel_low", "acc_coef"))
    r_target, r_status, r_overall = row["target"], row["status"], row["overall_status"]
    position_rows = dka._DEC_POSITION_ROWS  # solved as offsets from theta_sd0

    @numba.njit(cache=False, nogil=True, fastmath=False)
    def kernel(inputs, k_v, k_t1, k_t2, min_time, min_speed):
        n = inputs.shape[1]
        out = np.empty((n_rows, n), dtype=inputs.dtype)
        factors_ok = (
            (k_v > 0) and (k_v < 1) and (k_t1 > 0) and (k_t1 < 1) and (k_t2 > 0) and (k_t2 < 1)
            and (k_t1 + k_t2 < 1)
        )
        overall = 0
        for j in range(n):
            t_sd0, t_end = inputs[0, j], inputs[1, j]
            pos0, vel0, acc0, target = inputs[2, j], inputs[3, j], inputs[4, j], inputs[5, j]
            finite = (
                np.isfinite(t_sd0) and np.isfinite(t_end) and np.isfinite(pos0)
                and np.isfinite(vel0) and np.isfinite(acc0) and np.isfinite(target)
            )
            # Same precedence as dka._feasibility; comparisons put NaN in the failing branch.
            status = 0
            if not (abs(vel0) >= min_speed):
                status = 1
            if not ((t_end - t_sd0) >= min_time):
                status = 2
            if not factors_ok:
                status = 3
            if not finite:
                status = 4
            ok = status == 0
            if ok:
                remaining, kt1, kt2, kv = t_end - t_sd0, k_t1, k_t2, k_v
                t_s, p_s, v_s, a_s, g_s = t_sd0, pos0, vel0, acc0, target
            else:
                remaining, kt1, kt2, kv = 1.0, 0.2, 0.2, 0.6
                t_s = p_s = v_s = a_s = g_s = 0.0
            dec = kt1 * remaining  # eq. (18)
            low = kt2 * remaining  # eq. (21)
            acc_dur = remaining - dec - low
            vel_sdd = kv * v_s  # eq. (17)
            dv = vel_sdd - v_s
            off_lvk0 = 0.5 * dec * (v_s + vel_sdd)
            data = (
                dec * v_s,
                dec * dec * a_s,
                dec * (v_s * tau2 + dv * (tau2**3 - 0.5 * tau2**4)),
                dec * (v_s * tau3 + dv * (tau3**3 - 0.5 * tau3**4)),
                off_lvk0,
                dec * vel_sdd,
            )
            inv_dec = 1.0 / dec
            for i in range(14):
                c = 0.0
                for k in range(6):
                    c += gain_arr[k, i] * data[k]
                p = powers_arr[i]
                if p:
                    c *= inv_dec**p
                if i == position_rows[0] or i == position_rows[1] or i == position_rows[2]:
                    c += p_s
                out[r_dec + i, j] = c
            # Accelerating quintic, eqs. (23)-(24), closed form (see dka_plan).
            off_a0 = off_lvk0 + vel_sdd * low
            h = (g_s - p_s) - off_a0
            v = acc_dur * vel_sdd
            inv_acc = 1.0 / acc_dur
            out[r_sd0, j] = t_sd0
            out[r_sd2, j] = t_s + dec * tau2
            out[r_sd3, j] = t_s + dec * tau3
            out[r_lvk0, j] = t_s + dec
            out[r_a0, j] = t_s + dec + low
            out[r_end, j] = t_end
            out[r_pos_lvk0, j] = p_s + off_lvk0
            out[r_vel_low, j] = vel_sdd
            out[r_acc, j] = p_s + off_a0
            out[r_acc + 1, j] = vel_sdd
            out[r_acc + 2, j] = 0.0
            out[r_acc + 3, j] = (10.0 * h - 6.0 * v) * inv_acc**3
            out[r_acc + 4, j] = (-15.0 * h + 8.0 * v) * inv_acc**4
            out[r_acc + 5, j] = (6.0 * h - 3.0 * v) * inv_acc**5
            out[r_target, j] = target
            out[r_status, j] = status
            overall = max(overall, status)
        for j in range(n):
            out[r_overall, j] = overall
        return out

    return kernel

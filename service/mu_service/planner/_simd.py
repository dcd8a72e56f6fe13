"""Explicit SIMD for the batched backward pass (:mod:`._multisolve`): LLVM vector
operations emitted through numba intrinsics, eight right-hand sides at a time.

numba leaves LLVM's SLP vectorizer off (``NUMBA_SLP_VECTORIZE=0``, since it
miscompiled: numba/numba#8852), so the eight independent per-column operations of a
batch's row stay scalar code, whose cost was most of the pass (a 512² batch of 8:
59 ms, of which the row gathers, scalings, stores and the eight-lane dot products,
not the factor's reading).  These intrinsics do the same operations on two 4-wide
vectors, lane for lane: the same multiplies and adds in the same order (no FMA, no
reassociation), the same comparisons, powers of two built exactly, so every value
is bit for bit the scalar code's (tested against it, and the batched fields against
the stored ones).

The arrays are the pass's C-contiguous (positions or rows, R) work arrays, row
``t`` of right-hand side ``r`` at flat index ``t * R + r``; each intrinsic handles
the eight right-hand sides ``g..g+7`` and checks its argument types when compiled
(dtype and C layout), not its indices.

numba's on-disk cache is keyed on the caller's source file: a change here needs its
callers' module touched (or the cache cleared) to take effect."""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["gather8", "gather8_rows", "put8", "scale8", "solve_col8"]

_I64 = ir.IntType(64)
_VD = ir.VectorType(ir.DoubleType(), 4)
_VI = ir.VectorType(_I64, 4)


def _is(t, dtype) -> bool:
    return isinstance(t, types.Array) and t.layout == "C" and t.dtype == dtype


def _is_int(t) -> bool:
    return isinstance(t, types.Integer)


def _i64(context, builder, v, t):
    return context.cast(builder, v, t, types.int64)


def _data(context, builder, t, v):
    return context.make_array(t)(context, builder, v).data


def _vptr(builder, p, off, vt=_VD):
    """A pointer to the 4-vector at element ``off`` of ``p``."""
    return builder.bitcast(builder.gep(p, [off]), vt.as_pointer())


def _splat(builder, x):
    v = builder.insert_element(ir.Constant(_VD, ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, ir.Constant(_VD, ir.Undefined),
                                  ir.Constant(ir.VectorType(ir.IntType(32), 4), [0, 0, 0, 0]))


def _lane(builder, vec, i):
    return builder.extract_element(vec, ir.Constant(ir.IntType(32), i))


def _gather_codegen(indexed: bool):
    def codegen(context, builder, signature, args):
        at = signature.args
        XMp, XEp = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        Mp, Ep = _data(context, builder, at[7], args[7]), _data(context, builder, at[8], args[8])
        Emp = _data(context, builder, at[10], args[10])
        ioff, n, R, g, ooff, eg = (_i64(context, builder, args[i], at[i]) for i in (3, 4, 5, 6, 9, 11))
        zero = ir.Constant(_VD, [0.0] * 4)
        emax = [cgutils.alloca_once_value(builder, builder.load(_vptr(builder, Emp, builder.add(eg, _I64(h)), _VI),
                                                                align=8))
                for h in (0, 4)]
        idx = _data(context, builder, at[2], args[2]) if indexed else None
        with cgutils.for_range(builder, n) as loop:
            t = loop.index
            if indexed:
                q = builder.load(builder.gep(idx, [builder.add(ioff, t)]))
                q = context.cast(builder, q, at[2].dtype, types.int64)
            else:
                q = builder.add(ioff, t)
            src = builder.add(builder.mul(q, R), g)
            dst = builder.add(builder.mul(builder.add(ooff, t), R), g)
            for hh, h in enumerate((0, 4)):
                mm = builder.load(_vptr(builder, XMp, builder.add(src, _I64(h))), align=8)
                ee = builder.load(_vptr(builder, XEp, builder.add(src, _I64(h)), _VI), align=8)
                builder.store(mm, _vptr(builder, Mp, builder.add(dst, _I64(h))), align=8)
                builder.store(ee, _vptr(builder, Ep, builder.add(dst, _I64(h)), _VI), align=8)
                cur = builder.load(emax[hh])
                # the scalar code's `mm != 0.0 and ee > E[r]` (!= is true for NaN)
                take = builder.and_(builder.fcmp_unordered("!=", mm, zero), builder.icmp_signed(">", ee, cur))
                builder.store(builder.select(take, ee, cur), emax[hh])
        for hh, h in enumerate((0, 4)):
            builder.store(builder.load(emax[hh]), _vptr(builder, Emp, builder.add(eg, _I64(h)), _VI), align=8)
        return context.get_dummy_value()

    return codegen


def _gather_sig(XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg):
    if not (_is(XM, types.float64) and _is(XE, types.int64) and _is(M, types.float64) and _is(E, types.int64)
            and _is(Emax, types.int64) and isinstance(idx, types.Array) and _is_int(idx.dtype)
            and all(_is_int(x) for x in (ioff, n, R, g, ooff, eg))):
        return None
    return types.void(XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg)


@intrinsic
def gather8(typingctx, XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg):  # noqa: ARG001 (numba's signature)
    """For t < n and r = g..g+7: row ``q = idx[ioff + t]`` of XM (float64) and XE (int64)
    into row ``ooff + t`` of M and E, and ``Emax[eg + r - g]`` raised to ``XE[q, r]``
    where ``XM[q, r] != 0`` (a front's ring rows and its largest input exponents)."""
    sig = _gather_sig(XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg)
    return (sig, _gather_codegen(True)) if sig is not None else None


@intrinsic
def gather8_rows(typingctx, XM, XE, idx, p0, n, R, g, M, E, ooff, Emax, eg):  # noqa: ARG001
    """:func:`gather8` of the consecutive rows ``q = p0 + t`` (a front's pivots; idx is
    not read)."""
    sig = _gather_sig(XM, XE, idx, p0, n, R, g, M, E, ooff, Emax, eg)
    return (sig, _gather_codegen(False)) if sig is not None else None


@intrinsic
def scale8(typingctx, M, E, n, R, g, Emax, eg, Y):  # noqa: ARG001
    """For t < n and r = g..g+7: ``Y[t, r] = M[t, r] * 2**-d``, ``d = Emax[eg + r - g] -
    E[t, r]``, where d <= 1100, else 0.0: the scalar code's ``M * _P2N[d]``.  The power
    of two is built from its bits (normal to d = 1022, subnormal to 1074, zero past),
    so it is the table's value and the product has the same one rounding; d < 0 (which
    only a zero M has) gives a zero factor, as the table's entry does times zero."""
    if not (_is(M, types.float64) and _is(E, types.int64) and _is(Emax, types.int64) and _is(Y, types.float64)
            and all(_is_int(x) for x in (n, R, g, eg))):
        return None
    sig = types.void(M, E, n, R, g, Emax, eg, Y)

    def codegen(context, builder, signature, args):
        at = signature.args
        Mp, Ep = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        Emp, Yp = _data(context, builder, at[5], args[5]), _data(context, builder, at[7], args[7])
        n, R, g, eg = (_i64(context, builder, args[i], at[i]) for i in (2, 3, 4, 6))

        def const(v):
            return ir.Constant(_VI, [v] * 4)

        em = [builder.load(_vptr(builder, Emp, builder.add(eg, _I64(h)), _VI), align=8) for h in (0, 4)]
        with cgutils.for_range(builder, n) as loop:
            off = builder.add(builder.mul(loop.index, R), g)
            for hh, h in enumerate((0, 4)):
                o = builder.add(off, _I64(h))
                mm = builder.load(_vptr(builder, Mp, o), align=8)
                d = builder.sub(em[hh], builder.load(_vptr(builder, Ep, o, _VI), align=8))
                # out-of-range shifts give poison, but only in lanes the selects drop
                normal = builder.shl(builder.sub(const(1023), d), const(52))
                subnormal = builder.shl(const(1), builder.sub(const(1074), d))
                bits = builder.select(builder.icmp_signed("<=", d, const(1022)), normal,
                                      builder.select(builder.icmp_signed("<=", d, const(1074)), subnormal, const(0)))
                bits = builder.select(builder.icmp_signed("<", d, const(0)), const(0), bits)
                y = builder.fmul(mm, builder.bitcast(bits, _VD))
                y = builder.select(builder.icmp_signed(">", d, const(1100)), ir.Constant(_VD, [0.0] * 4), y)
                builder.store(y, _vptr(builder, Yp, o), align=8)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def solve_col8(typingctx, Lx, base, c, k, b, yP, yR, R, g, safe):  # noqa: ARG001
    """Column c of a plain front's ``L^T y = z`` (k pivots, b ring entries, the front's
    block at ``Lx[base:]``) for r = g..g+7: ``s = sum_{i=c+1}^{k-1} Lx[base + i] yP[i, r]
    + sum_{t<b} Lx[base + k + t] yR[t, r]``, each lane's terms in that order from 0.0
    (a multiply, then an add), then ``yP[c, r] = (yP[c, r] - s) / Lx[base + c]``.
    Returns the bit mask (bit r - g) of the lanes whose new value is not ``>= safe``."""
    if not (_is(Lx, types.float64) and _is(yP, types.float64) and _is(yR, types.float64)
            and all(_is_int(x) for x in (base, c, k, b, R, g)) and isinstance(safe, types.Float)):
        return None
    sig = types.int64(Lx, base, c, k, b, yP, yR, R, g, safe)

    def codegen(context, builder, signature, args):
        at = signature.args
        Lp = _data(context, builder, at[0], args[0])
        Pp, Qp = _data(context, builder, at[5], args[5]), _data(context, builder, at[6], args[6])
        base, c, k, b, R, g = (_i64(context, builder, args[i], at[i]) for i in (1, 2, 3, 4, 7, 8))
        safe = context.cast(builder, args[9], at[9], types.float64)
        acc = [cgutils.alloca_once_value(builder, ir.Constant(_VD, [0.0] * 4)) for _ in range(2)]

        def terms(Yp, loff, yoff, n):
            with cgutils.for_range(builder, n) as loop:
                j = loop.index
                lv = _splat(builder, builder.load(builder.gep(Lp, [builder.add(loff, j)])))
                yo = builder.add(yoff, builder.mul(j, R))
                for h in range(2):
                    y = builder.load(_vptr(builder, Yp, builder.add(yo, _I64(4 * h))), align=8)
                    builder.store(builder.fadd(builder.load(acc[h]), builder.fmul(lv, y)), acc[h])

        c1 = builder.add(c, _I64(1))
        terms(Pp, builder.add(base, c1), builder.add(builder.mul(c1, R), g), builder.sub(k, c1))
        terms(Qp, builder.add(base, k), g, b)
        dg = _splat(builder, builder.load(builder.gep(Lp, [builder.add(base, c)])))
        sv = _splat(builder, safe)
        yc = builder.add(builder.mul(c, R), g)
        mask = _I64(0)
        for h in range(2):
            p = _vptr(builder, Pp, builder.add(yc, _I64(4 * h)))
            v = builder.fdiv(builder.fsub(builder.load(p, align=8), builder.load(acc[h])), dg)
            builder.store(v, p, align=8)
            bad = builder.not_(builder.fcmp_ordered(">=", v, sv))  # `not v >= safe`: NaN is bad
            for lane in range(4):
                bit = builder.zext(_lane(builder, bad, lane), _I64)
                mask = builder.or_(mask, builder.shl(bit, _I64(4 * h + lane)))
        return mask

    return sig, codegen


@intrinsic
def put8(typingctx, XM, XE, q, R, g, yP, t, E, lo, hi):  # noqa: ARG001
    """``XM[q, r] = yP[t, r]`` and ``XE[q, r] = E[r]`` for r = g..g+7 if all eight values
    are within [lo, hi] (then each is what the scalar store keeps as it is): returns 1;
    otherwise stores nothing and returns 0."""
    if not (_is(XM, types.float64) and _is(XE, types.int64) and _is(yP, types.float64) and _is(E, types.int64)
            and all(_is_int(x) for x in (q, R, g, t)) and isinstance(lo, types.Float) and isinstance(hi, types.Float)):
        return None
    sig = types.int64(XM, XE, q, R, g, yP, t, E, lo, hi)

    def codegen(context, builder, signature, args):
        at = signature.args
        XMp, XEp = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        Pp, Ep = _data(context, builder, at[5], args[5]), _data(context, builder, at[7], args[7])
        q, R, g, t = (_i64(context, builder, args[i], at[i]) for i in (2, 3, 4, 6))
        lo = _splat(builder, context.cast(builder, args[8], at[8], types.float64))
        hi = _splat(builder, context.cast(builder, args[9], at[9], types.float64))
        src = builder.add(builder.mul(t, R), g)
        dst = builder.add(builder.mul(q, R), g)
        vs = [builder.load(_vptr(builder, Pp, builder.add(src, _I64(4 * h))), align=8) for h in range(2)]
        both = builder.and_(*[builder.and_(builder.fcmp_ordered(">=", v, lo), builder.fcmp_ordered("<=", v, hi))
                              for v in vs])
        allin = _lane(builder, both, 0)
        for lane in range(1, 4):
            allin = builder.and_(allin, _lane(builder, both, lane))
        with builder.if_then(allin, likely=True):
            for h in range(2):
                builder.store(vs[h], _vptr(builder, XMp, builder.add(dst, _I64(4 * h))), align=8)
                ev = builder.load(_vptr(builder, Ep, builder.add(g, _I64(4 * h)), _VI), align=8)
                builder.store(ev, _vptr(builder, XEp, builder.add(dst, _I64(4 * h)), _VI), align=8)
        return builder.zext(allin, _I64)

    return sig, codegen

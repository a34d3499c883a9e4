"""Does a hand-derived VJP make the shading gradient faster on XLA CPU? A measured probe.

    .venv/bin/python benchmarks/hand_vjp.py            # 1024 x 1024, 4 lights (about 30 s)
    .venv/bin/python benchmarks/hand_vjp.py --quick    # 64 x 64 (a test)

The workload of ``benchmarks/shading.py`` (point lights, attenuation, Blinn-Phong, per-pixel
maps, float32). The backward pass of ``sum(w * I)`` with respect to every light and material
parameter is written out by hand, on component planes, in plain ``jax.numpy``: per light

    A_c   = Ia_c ka_c + Id_c kd_c lam + Is_c ks_c spec,      I_c += att A_c
    g_att = sum_c w_c A_c,  g_lam = att sum_c w_c Id_c kd_c,  g_spec = att sum_c w_c Is_c ks_c
    g_q   = -g_att / q^2 where 1/q < 1,   q = c1 + c2 d + c3 d^2
    g_L   = [N.L > 0] g_lam N + g_H,      g_H = g_(N.H) (N - (N.H) H) / |L + V|
    g_p   = (g_L - L (L . g_L)) / d + g_q (c2 + 2 c3 d) L

and the map cotangents ``w att Ia``, ``w att Id lam``, ``w att Is spec``,
``g_spec spec log(N.H)`` summed over the lights. It is timed against ``jax.value_and_grad`` of
``dl.shade`` (a custom JVP whose transpose is JAX's VJP of the tiled formulation), the
gradients are compared, and the number of kernels (fusions) XLA made of each is printed.
``fused_backward`` computes the same cotangents laid out like the forward pass (see its
docstring), ``tiled_hand_backward`` runs ``hand_backward`` 16 rows at a time, and
``stacked_hand_backward`` lays tiles out as ``dl.shade``'s reverse mode does (the lights on an
array axis, each tile's inputs carried into its iteration). Nothing here is used by the
library, whose reverse mode is JAX's VJP of the equation and covers every light type, fog and
specular model; the README ("Performance") quotes the measured comparison.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import shading  # noqa: E402

import difflight as dl  # noqa: E402

TINY = float(np.finfo(np.float32).tiny)


def _unit(v):
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    inv = jax.lax.rsqrt(sq)
    return [c * inv for c in v], sq * inv, inv


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def hand_backward(maps, lights, ambient_global, w):
    """Cotangents of ``sum(w * I)``: maps ``(ka, kd, ks, shininess, emissive)`` and per-light
    sums ``(N, 15)``: position (3), attenuation (3), ambient (3), diffuse (3), specular (3)."""
    n, pos, kd, ka, ks, ns = maps
    ns = ns[0]
    nh, _, _ = _unit(n)
    view, _, _ = _unit([-c for c in pos])

    def one(carry, light):
        g_ka, g_kd, g_ks, g_ns = carry
        p, ia, id_, is_, c = light
        to_light, d, inv_d = _unit([p[i] - pos[i] for i in range(3)])
        ndl = _dot(nh, to_light)
        lam = jnp.maximum(ndl, 0)
        half, _, inv_h = _unit([to_light[i] + view[i] for i in range(3)])
        ndh = _dot(nh, half)
        cos = jnp.clip(ndh, 0, 1)
        ok = (ndl > 0) & (cos > TINY)
        log_c = jnp.log(jnp.where(ok, cos, 1))
        spec = jnp.where(ok, jnp.exp(ns * log_c), 0)
        inv_q = 1 / (c[0] + c[1] * d + c[2] * d * d)
        att = jnp.minimum(inv_q, 1)
        col = lambda v: v[:, None, None]  # noqa: E731
        a = col(ia) * ka + col(id_) * kd * lam + col(is_) * ks * spec
        wa = w * att
        g_q = jnp.where(inv_q < 1, -jnp.sum(w * a, 0) * inv_q * inv_q, 0)
        g_lam = jnp.sum(wa * col(id_) * kd, 0)
        g_spec = jnp.sum(wa * col(is_) * ks, 0)
        g_cos = jnp.where(ok, g_spec * spec * ns / jnp.where(ok, cos, 1), 0)
        g_ndh = jnp.where((ndh > 0) & (ndh < 1), g_cos, 0)
        g_half = [g_ndh * (nh[i] - ndh * half[i]) * inv_h for i in range(3)]
        g_ndl = jnp.where(ndl > 0, g_lam, 0)
        g_l = [g_ndl * nh[i] + g_half[i] for i in range(3)]
        l_g = _dot(to_light, g_l)
        g_d = g_q * (c[1] + 2 * c[2] * d)
        g_p = [(g_l[i] - to_light[i] * l_g) * inv_d + g_d * to_light[i] for i in range(3)]
        per_pixel = (g_p + [g_q, g_q * d, g_q * d * d] + [wa[i] * ka[i] for i in range(3)]
                     + [wa[i] * kd[i] * lam for i in range(3)]
                     + [wa[i] * ks[i] * spec for i in range(3)])
        sums = jnp.stack([jnp.sum(x) for x in per_pixel])
        carry = (g_ka + wa * col(ia), g_kd + wa * col(id_) * lam, g_ks + wa * col(is_) * spec,
                 g_ns + g_spec * spec * log_c)
        return carry, sums

    zero = jnp.zeros_like(w)
    (g_ka, g_kd, g_ks, g_ns), sums = jax.lax.scan(
        one, (w * ambient_global[:, None, None], zero, zero, jnp.zeros_like(ns)), lights)
    return (g_ka, g_kd, g_ks, g_ns, w), sums, jnp.sum(w * ka, (1, 2))


def _unit_w(v):
    """``(v / |v|, |v|, 1 / |v|)`` with the rsqrt behind a ``where`` (its only user)."""
    sq = _dot(v, v)
    ok = sq > TINY
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1)), 0)
    return [c * inv for c in v], sq * inv, inv


def _light_geometry(domain, normal, pos, ns, p, c):
    """One light's per-pixel quantities on ``domain`` (``(K, H, W)``: K output slots), every
    expensive op wrapped in a ``where`` so that it has one user, as in ``difflight._fast``."""
    b = lambda a: jnp.broadcast_to(a, domain)  # noqa: E731
    nh, _, _ = _unit_w([b(x) for x in normal])
    view, _, _ = _unit_w([-b(x) for x in pos])
    to_light, d, inv_d = _unit_w([p[i] - b(pos[i]) for i in range(3)])
    ndl = _dot(nh, to_light)
    half, _, inv_h = _unit_w([to_light[i] + view[i] for i in range(3)])
    ndh = _dot(nh, half)
    cos = jnp.clip(ndh, 0, 1)
    ok = (ndl > 0) & (cos > TINY)
    nsb = b(ns)
    spec = jnp.where(ok, jnp.exp(nsb * jnp.log(jnp.where(ok, cos, 1))), 0)
    q = c[0] + c[1] * d + c[2] * d * d
    inv_q = jnp.where(q > 0, 1 / jnp.where(q > 0, q, 1), 0)
    return dict(nh=nh, l=to_light, d=d, inv_d=inv_d, ndl=ndl, lam=jnp.maximum(ndl, 0),
                half=half, inv_h=inv_h, ndh=ndh, ok=ok, cos=cos, ns=nsb, spec=spec, inv_q=inv_q,
                att=jnp.minimum(inv_q, 1))


def fused_backward(maps, lights, ambient_global, w):
    """The same cotangents as :func:`hand_backward`, laid out like the forward pass.

    Per light (unrolled, scalar light parameters) two fusions: ``S`` on ``(4, H, W)`` =
    ``att, att lam, att spec, att spec log(N.H)`` and ``T`` on ``(6, H, W)`` = the position
    cotangent's three components and ``g_q, g_q d, g_q d^2``, each slot recomputing the light's
    whole chain; the rest are contractions over the light axis (``einsum``). ``S + 0 * sum(S)``
    is there only because XLA then keeps ``S`` in one fusion (measured; without it the
    expensive ops became five separate kernels)."""
    n, pos, kd, ka, ks, ns = maps
    ns = ns[0]
    lp, ia, id_, is_, c = lights
    n_lights = lp.shape[0]
    wka, wkd, wks = w * ka, w * kd, w * ks
    dom4, dom6 = (4,) + ns.shape, (6,) + ns.shape
    sel4 = jax.lax.broadcasted_iota(jnp.int32, dom4, 0)
    sel6 = jax.lax.broadcasted_iota(jnp.int32, dom6, 0)
    s_planes = []
    for i in range(n_lights):
        g = _light_geometry(dom4, n, pos, ns, lp[i], c[i])
        third = g["ok"] & (sel4 == 3)
        log_c = jnp.where(third, jnp.log(jnp.where(third, g["cos"], 1)), 0)
        factor = jnp.where(sel4 == 0, 1, jnp.where(
            sel4 == 1, g["lam"], g["spec"] * jnp.where(sel4 == 3, log_c, 1)))
        s = g["att"] * factor
        s_planes.append(s + 0.0 * jnp.sum(s))
    s = jnp.stack(s_planes, 1)  # (4, N, H, W)
    att, att_lam, att_spec, att_spec_log = s[0], s[1], s[2], s[3]
    g_ka = w * (ambient_global[:, None, None] + jnp.einsum("nc,nhw->chw", ia, att))
    g_kd = w * jnp.einsum("nc,nhw->chw", id_, att_lam)
    g_ks = w * jnp.einsum("nc,nhw->chw", is_, att_spec)
    u0 = jnp.einsum("nc,chw->nhw", ia, wka)
    u1 = jnp.einsum("nc,chw->nhw", id_, wkd)
    u2 = jnp.einsum("nc,chw->nhw", is_, wks)
    g_ns = jnp.sum(u2 * att_spec_log, 0)
    colours = [jnp.einsum("nhw,chw->nc", a, m)
               for a, m in ((att, wka), (att_lam, wkd), (att_spec, wks))]
    geometric = []
    for i in range(n_lights):
        g = _light_geometry(dom6, n, pos, ns, lp[i], c[i])
        b = lambda a: jnp.broadcast_to(a, dom6)  # noqa: E731
        g_att = b(u0[i]) + g["lam"] * b(u1[i]) + g["spec"] * b(u2[i])
        g_q = jnp.where(g["inv_q"] < 1, -g_att * g["inv_q"] * g["inv_q"], 0)
        g_lam, g_spec = g["att"] * b(u1[i]), g["att"] * b(u2[i])
        g_cos = jnp.where(g["ok"], g_spec * g["spec"] * g["ns"] / jnp.where(g["ok"], g["cos"], 1),
                          0)
        g_ndh = jnp.where((g["ndh"] > 0) & (g["ndh"] < 1), g_cos, 0)
        g_ndl = jnp.where(g["ndl"] > 0, g_lam, 0)
        g_l = [g_ndl * g["nh"][k] + g_ndh * (g["nh"][k] - g["ndh"] * g["half"][k]) * g["inv_h"]
               for k in range(3)]
        l_g = _dot(g["l"], g_l)
        pick = lambda v: jnp.where(sel6 == 0, v[0], jnp.where(sel6 == 1, v[1], v[2]))  # noqa: E731
        g_d = g_q * (c[i, 1] + 2 * c[i, 2] * g["d"])
        g_p = (pick(g_l) - pick(g["l"]) * l_g) * g["inv_d"] + g_d * pick(g["l"])
        d = g["d"]
        t = jnp.where(sel6 < 3, g_p, g_q * jnp.where(sel6 == 3, 1, jnp.where(sel6 == 4, d, d * d)))
        geometric.append(jnp.sum(t, axis=(1, 2)))
    sums = jnp.concatenate([jnp.stack(geometric)] + colours, axis=1)  # (N, 15)
    return (g_ka, g_kd, g_ks, g_ns, w), sums, jnp.sum(wka, (1, 2))


def tiled_hand_backward(maps, lights, ambient_global, w, rows: int = 16):
    """:func:`hand_backward` run ``rows`` image rows at a time (a ``lax.map`` over tiles), as
    ``dl.shade``'s reverse mode tiles the samples: are tiles what pays, or hand derivation?"""
    height = w.shape[1]
    n = height // rows

    def cut(a):  # (c, H, W) -> (tiles, c, rows, W)
        return jnp.moveaxis(a.reshape(a.shape[0], n, rows, a.shape[2]), 1, 0)

    def join(a):  # (tiles, [c,] rows, W) -> ([c,] H, W)
        if a.ndim == 3:
            return a.reshape(height, a.shape[2])
        return jnp.moveaxis(a, 0, 1).reshape(a.shape[1], height, a.shape[3])

    ct, sums, wka = jax.lax.map(lambda x: hand_backward(x[0], lights, ambient_global, x[1]),
                                (tuple(cut(m) for m in maps), cut(w)))
    return tuple(join(a) for a in ct), sums.sum(0), wka.sum(0)


def _stacked_tile(maps, lights, ambient_global, w):
    """:func:`hand_backward` on one tile (planes ``(T,)``) with the lights on an array axis:
    every per-light quantity is one ``(N, T)`` array, the colour sums and map cotangents are
    contractions over the light axis (dots)."""
    n, pos, kd, ka, ks, ns = maps
    ns = ns[0]
    p, ia, id_, is_, c = lights
    col = lambda a: a[:, None]  # noqa: E731
    nh, _, _ = _unit_w(list(n))
    view, _, _ = _unit_w([-x for x in pos])
    to_light, d, inv_d = _unit_w([col(p[:, i]) - pos[i] for i in range(3)])  # (N, T)
    ok_d = inv_d > 0
    ndl = _dot(nh, to_light)
    lit = ndl > 0
    lam = jnp.where(lit, ndl, 0)
    half, _, inv_h = _unit_w([to_light[i] + view[i] for i in range(3)])
    ndh = _dot(nh, half)
    cos = jnp.clip(ndh, 0, 1)
    ok = lit & (cos > TINY)
    log_c = jnp.log(jnp.where(ok, cos, 1))
    spec = jnp.where(ok, jnp.exp(ns * log_c), 0)
    c1, c2, c3 = col(c[:, 0]), col(c[:, 1]), col(c[:, 2])
    q = c1 + d * (c2 + c3 * d)
    unclamped = q > 1
    att = jnp.where(unclamped, 1 / jnp.where(unclamped, q, 1), 1)
    wa, wd, ws = att, att * lam, att * spec
    mix = lambda a, b: jnp.einsum("nc,nt->ct", a, b)  # noqa: E731
    wka, wkd, wks = w * ka, w * kd, w * ks
    g_ka = w * (col(ambient_global) + mix(ia, wa))
    g_kd, g_ks = w * mix(id_, wd), w * mix(is_, ws)
    over = lambda a, m: jnp.einsum("nc,ct->nt", a, m)  # noqa: E731
    u_a, u_d, u_s = over(ia, wka), over(id_, wkd), over(is_, wks)
    g_q = jnp.where(unclamped, -(u_a + lam * u_d + spec * u_s) * att * att, 0)
    g_lam, g_spec = att * u_d, att * u_s
    g_ns = jnp.sum(g_spec * spec * log_c, 0)
    g_ndh = jnp.where(ok & (ndh < 1), g_spec * ns * spec / jnp.where(ok, cos, 1), 0)
    g_ndl = jnp.where(lit, g_lam, 0)
    g_l = [g_ndl * nh[i] + g_ndh * (nh[i] - ndh * half[i]) * inv_h for i in range(3)]
    l_g = _dot(to_light, g_l)
    g_d = g_q * (c2 + 2 * c3 * d)
    g_p = [jnp.where(ok_d, (g_l[i] - to_light[i] * l_g) * inv_d, 0) + g_d * to_light[i]
           for i in range(3)]
    geometric = [jnp.sum(x, 1) for x in g_p + [g_q, g_q * d, g_q * d * d]]
    colours = [jnp.einsum("nt,ct->nc", a, m) for a, m in ((wa, wka), (wd, wkd), (ws, wks))]
    sums = jnp.concatenate([jnp.stack(geometric, 1)] + colours, axis=1)  # (N, 15)
    return (g_ka, g_kd, g_ks, g_ns, w), sums, jnp.sum(wka, 1)


def stacked_hand_backward(maps, lights, ambient_global, w, tile: int = 16384):
    """:func:`_stacked_tile` over tiles of ``tile`` samples, each tile's inputs carried into
    its iteration by the one before (as ``dl.shade``'s reverse mode does: read through the
    loop index inside the kernels, XLA CPU's loops stay scalar code)."""
    c, height, width = w.shape
    samples = height * width
    n = samples // tile
    if n * tile != samples:
        raise ValueError(f"tile {tile} must divide the {samples} samples")

    def cut(a):  # (c, H, W) -> (c, tiles, tile)
        return a.reshape(a.shape[0], n, tile)

    inputs = [cut(m) for m in maps] + [cut(w)]

    def take(k):
        k = jnp.minimum(k, n - 1)
        return [jax.lax.dynamic_index_in_dim(a, k, 1, keepdims=False) for a in inputs]

    def body(carry, _):
        sums, wka, cur, k = carry
        ct, s, wk = _stacked_tile(cur[:-1], lights, ambient_global, cur[-1])
        return (sums + s, wka + wk, take(k + 1), k + 1), ct

    zero = (jnp.zeros((lights[0].shape[0], 15), w.dtype), jnp.zeros(c, w.dtype))
    (sums, wka, _, _), ct = jax.lax.scan(body, zero + (take(0), 0), length=n)
    join = lambda a: jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (height, width))  # noqa: E731
    return tuple(join(a) for a in ct), sums, wka


def n_kernels(exe) -> int:
    """Fusion instructions in the optimised module (the loop bodies' included)."""
    return len(re.findall(r" fusion\(", exe.as_text()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write hand_vjp.json here")
    a = ap.parse_args(argv)
    size, n_lights, reps = (64, 2, 3) if a.quick else (1024, 4, 7)
    x = shading.make_inputs(size, size, n_lights)
    planar = lambda k: jnp.asarray(np.moveaxis(x[k], -1, 0))  # noqa: E731
    maps = tuple(planar(k) for k in ("normal", "position", "albedo", "ka", "ks", "shininess"))
    lights = tuple(jnp.asarray(x[k]) for k in ("light_position", "ambient", "diffuse",
                                                "specular", "attenuation"))
    w_hw3 = np.random.default_rng(1).uniform(0, 1, (size, size, 3)).astype(np.float32)
    w = jnp.asarray(np.moveaxis(w_hw3, -1, 0))

    args = (maps, lights, jnp.asarray(x["global_ambient"]), w)
    _, dl_vg = shading.dl_functions()
    _, dl_args = shading.dl_args(x, jnp.asarray(w_hw3))
    ours, ours_compile = shading.compiled(dl_vg, dl_args)
    ours_ms = shading.summary(shading.run_times(lambda: ours(*dl_args), reps))
    named = shading.dl_grads_by_name(ours(*dl_args)[1])
    to_hw = lambda v: np.moveaxis(np.asarray(v), 0, -1)  # noqa: E731
    result = {"size": size, "lights": n_lights, "load_average": os.getloadavg()[0],
              "dl_value_and_grad": {**ours_ms, "compile_s": ours_compile,
                                    "kernels": n_kernels(ours)}}
    variants = (("hand_backward", hand_backward), ("tiled_hand_backward", tiled_hand_backward),
                ("fused_backward", fused_backward),
                ("stacked_hand_backward", functools.partial(
                    stacked_hand_backward, tile=min(16384, size * size))))
    for name, fn in variants:
        # The same XLA options as dl.shade's (benchmarks/shading.py jits it with them).
        exe, seconds = shading.compiled(
            jax.jit(fn, compiler_options=dl.compiler_options()), args)
        times = shading.summary(shading.run_times(lambda exe=exe: exe(*args), reps))
        (g_ka, g_kd, g_ks, g_ns, _), sums, _ = exe(*args)
        sums = np.asarray(sums)
        errors = {
            "light_position": shading.rel_err(sums[:, 0:3], named["light_position"]),
            "attenuation": shading.rel_err(sums[:, 3:6], named["attenuation"]),
            "ambient": shading.rel_err(sums[:, 6:9], named["ambient"]),
            "diffuse": shading.rel_err(sums[:, 9:12], named["diffuse"]),
            "specular": shading.rel_err(sums[:, 12:15], named["specular"]),
            "ka": shading.rel_err(to_hw(g_ka), named["ka"]),
            "albedo": shading.rel_err(to_hw(g_kd), named["albedo"]),
            "ks": shading.rel_err(to_hw(g_ks), named["ks"]),
            "shininess": shading.rel_err(to_hw(g_ns[None]), named["shininess"]),
        }
        result[name] = {**times, "compile_s": seconds, "kernels": n_kernels(exe),
                        "gradient_rel_err": errors}
    print(json.dumps(result, indent=1))
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "hand_vjp.json").write_text(json.dumps(result, indent=1) + "\n")
    bad = {f"{name}.{k}": v for name, _ in variants
           for k, v in result[name]["gradient_rel_err"].items() if not v < 1e-3}
    if bad:
        print(f"DISAGREEMENT: {bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

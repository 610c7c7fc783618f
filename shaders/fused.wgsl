// A whole MLP in one dispatch. Each workgroup takes ROWS rows of one member (workgroup_id.y)
// through every layer; the activations between layers never leave workgroup memory, so the
// hidden layers cost no global traffic and no dispatch boundary.
//   h_0 = clip(norm(X)),  h_l = act_l(h_{l-1} W_l + b_l),  Y = h_L * out_scale + out_shift
// Layers of any width up to MAX_WIDTH (inputs and outputs), at most 8 of them.
//
// `h` holds the current layer's input transposed: column c is 8 vec4s (32 rows), quad q of it at
// c * 8 + (q ^ (c % 8)) (the xor spreads the columns' quads over the memory banks). So that
//  - a wide layer (more than NARROW_MAX outputs) reads one k of its 8 rows as 2 vec4s that are
//    the same for every lane of the subgroup (a broadcast), and its weights row with adjacent
//    lanes on adjacent columns: lane j takes columns j, j+32, j+64, j+96 (and 128 more), 8 rows
//    x 4 (or 8) columns an invocation, and its outputs' stores into `h` meet no bank conflict;
//  - a narrow layer (the 35- and 8-column output layers) gives each of the 4 subgroups a
//    quarter of k and each lane a row, reading adjacent floats of `h`, then sums the 4
//    partial products in workgroup memory.
// The whole of `h` is 32 KiB (the most lavapipe offers).
// W is row-major (k x w_stride, w_stride = n rounded up to a multiple of 4, zero-padded; the
// host pads the buffer's end so that a narrow layer may read 3 vec4s past its last row).

struct FusedLayer {
  k: u32, n: u32, act: u32, w_stride: u32,
  w_off: u32, w_member: u32, b_off: u32, b_member: u32,
}

struct Fused {
  m: u32, layers: u32, x_stride: u32, flags: u32,
  in_shift_off: u32, in_scale_off: u32, in_member: u32, clip: f32,
  out_scale_off: u32, out_shift_off: u32, out_member: u32, y_off: u32,
  y_stride: u32, y_member: u32, _pad0: u32, _pad1: u32,
  layer: array<FusedLayer, 8>,
}

@group(0) @binding(0) var<uniform> f: Fused;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<storage, read> wts4: array<vec4<f32>>;

const ROWS: u32 = 32u;
const NARROW_MAX: u32 = 64u;
const INVOCATIONS: u32 = 128u;

// MAX_WIDTH (256) columns of 8 quads; a narrow layer's 4 partial products (4 x 64 columns)
// take the same room.
var<workgroup> h: array<vec4<f32>, 2048>;

// Where quad q (rows 4q..4q+3) of column c lies in `h`.
fn hq(c: u32, q: u32) -> u32 {
  return c * 8u + (q ^ (c % 8u));
}

fn h_get(c: u32, r: u32) -> f32 {
  return h[hq(c, r / 4u)][r % 4u];
}

fn h_set(c: u32, r: u32, v: f32) {
  h[hq(c, r / 4u)][r % 4u] = v;
}

// The output of layer `l` for row r (of the tile), column c: bias, activation, and for the last
// layer the output map and the store to y; otherwise into `h` as the next layer's input.
fn emit(l: FusedLayer, z: u32, row0: u32, last: bool, r: u32, c: u32, v: f32) -> f32 {
  var o = activate(v + wts[l.b_off + z * l.b_member + c], l.act);
  if (last) {
    if ((f.flags & FLAG_OUT_AFFINE) != 0u) {
      let a = z * f.out_member + c;
      o = o * wts[f.out_scale_off + a] + wts[f.out_shift_off + a];
    }
    if (row0 + r < f.m) {
      y[f.y_off + z * f.y_member + (row0 + r) * f.y_stride + c] = o;
    }
  }
  return o;
}

// Column c's outputs for rows r0..r0+7 (component jj of each row's accumulator): emitted, and
// unless this is the last layer stored into `h` as 2 quads.
fn emit_column(l: FusedLayer, z: u32, row0: u32, last: bool, r0: u32, c: u32, jj: u32, q: Rows8) {
  if (c >= l.n) { return; }
  let lo = vec4<f32>(emit(l, z, row0, last, r0, c, q.r0[jj]), emit(l, z, row0, last, r0 + 1u, c, q.r1[jj]),
                     emit(l, z, row0, last, r0 + 2u, c, q.r2[jj]), emit(l, z, row0, last, r0 + 3u, c, q.r3[jj]));
  let hi = vec4<f32>(emit(l, z, row0, last, r0 + 4u, c, q.r4[jj]), emit(l, z, row0, last, r0 + 5u, c, q.r5[jj]),
                     emit(l, z, row0, last, r0 + 6u, c, q.r6[jj]), emit(l, z, row0, last, r0 + 7u, c, q.r7[jj]));
  if (!last) {
    h[hq(c, r0 / 4u)] = lo;
    h[hq(c, r0 / 4u + 1u)] = hi;
  }
}

fn emit_rows8(l: FusedLayer, z: u32, row0: u32, last: bool, r0: u32, c: u32, q: Rows8) {
  emit_column(l, z, row0, last, r0, c, 0u, q);
  emit_column(l, z, row0, last, r0, c + 32u, 1u, q);
  emit_column(l, z, row0, last, r0, c + 64u, 2u, q);
  emit_column(l, z, row0, last, r0, c + 96u, 3u, q);
}

// Weights of row wr at columns c, c+32, c+64, c+96; zero past the row's w_stride.
fn w_cols(wr: u32, c: u32, ws: u32) -> vec4<f32> {
  var b = vec4<f32>(0.0);
  if (c < ws) { b.x = wts[wr + c]; }
  if (c + 32u < ws) { b.y = wts[wr + c + 32u]; }
  if (c + 64u < ws) { b.z = wts[wr + c + 64u]; }
  if (c + 96u < ws) { b.w = wts[wr + c + 96u]; }
  return b;
}

// Rows 8g..8g+7 of inputs kk..kk+3 (a: rows 8g..8g+3, c: 8g+4..8g+7).
struct Inputs4 {
  a0: vec4<f32>, c0: vec4<f32>, a1: vec4<f32>, c1: vec4<f32>,
  a2: vec4<f32>, c2: vec4<f32>, a3: vec4<f32>, c3: vec4<f32>,
}

fn inputs4(kk: u32, g: u32) -> Inputs4 {
  return Inputs4(h[hq(kk, g * 2u)], h[hq(kk, g * 2u + 1u)], h[hq(kk + 1u, g * 2u)], h[hq(kk + 1u, g * 2u + 1u)],
                 h[hq(kk + 2u, g * 2u)], h[hq(kk + 2u, g * 2u + 1u)], h[hq(kk + 3u, g * 2u)], h[hq(kk + 3u, g * 2u + 1u)]);
}

// A layer of more than NARROW_MAX outputs: subgroup-sized group g of 32 invocations takes rows
// 8g..8g+7, lane j columns j + 32i (i < 4, and 4 more from 128 for more than 128 outputs).
fn wide_layer(t: u32, z: u32, row0: u32, l: FusedLayer, last: bool) {
  let lane = t % 32u;
  let g = t / 32u;
  let ws = l.w_stride;
  let wb = l.w_off + z * l.w_member;
  var q0: Rows8;
  var q1: Rows8;
  // k in blocks of 4, every load of a block issued before its products: one wait for the
  // weights (from L2) per 4 k instead of one per k
  let k4 = l.k - l.k % 4u;
  var kk = 0u;
  if (l.n > 128u) {
    for (; kk < k4; kk += 4u) {
      let wr = wb + kk * ws;
      let b00 = w_cols(wr, lane, ws);
      let b01 = w_cols(wr, lane + 128u, ws);
      let b10 = w_cols(wr + ws, lane, ws);
      let b11 = w_cols(wr + ws, lane + 128u, ws);
      let b20 = w_cols(wr + 2u * ws, lane, ws);
      let b21 = w_cols(wr + 2u * ws, lane + 128u, ws);
      let b30 = w_cols(wr + 3u * ws, lane, ws);
      let b31 = w_cols(wr + 3u * ws, lane + 128u, ws);
      let x = inputs4(kk, g);
      rows8_fma(&q0, x.a0, x.c0, b00);
      rows8_fma(&q1, x.a0, x.c0, b01);
      rows8_fma(&q0, x.a1, x.c1, b10);
      rows8_fma(&q1, x.a1, x.c1, b11);
      rows8_fma(&q0, x.a2, x.c2, b20);
      rows8_fma(&q1, x.a2, x.c2, b21);
      rows8_fma(&q0, x.a3, x.c3, b30);
      rows8_fma(&q1, x.a3, x.c3, b31);
    }
    for (; kk < l.k; kk++) {
      let wr = wb + kk * ws;
      let lo = h[hq(kk, g * 2u)];
      let hi = h[hq(kk, g * 2u + 1u)];
      rows8_fma(&q0, lo, hi, w_cols(wr, lane, ws));
      rows8_fma(&q1, lo, hi, w_cols(wr, lane + 128u, ws));
    }
  } else {
    for (; kk < k4; kk += 4u) {
      let wr = wb + kk * ws;
      let b0 = w_cols(wr, lane, ws);
      let b1 = w_cols(wr + ws, lane, ws);
      let b2 = w_cols(wr + 2u * ws, lane, ws);
      let b3 = w_cols(wr + 3u * ws, lane, ws);
      let x = inputs4(kk, g);
      rows8_fma(&q0, x.a0, x.c0, b0);
      rows8_fma(&q0, x.a1, x.c1, b1);
      rows8_fma(&q0, x.a2, x.c2, b2);
      rows8_fma(&q0, x.a3, x.c3, b3);
    }
    for (; kk < l.k; kk++) {
      rows8_fma(&q0, h[hq(kk, g * 2u)], h[hq(kk, g * 2u + 1u)], w_cols(wb + kk * ws, lane, ws));
    }
  }
  // every subgroup has read its input before any output overwrites it
  workgroupBarrier();
  emit_rows8(l, z, row0, last, g * 8u, lane, q0);
  if (l.n > 128u) {
    emit_rows8(l, z, row0, last, g * 8u, 128u + lane, q1);
  }
  workgroupBarrier();
}

// 16 quads of columns of one row (a narrow layer's accumulators), named so that no private
// array is indexed at run time.
struct Cols64 {
  c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32>,
  c4: vec4<f32>, c5: vec4<f32>, c6: vec4<f32>, c7: vec4<f32>,
  c8: vec4<f32>, c9: vec4<f32>, c10: vec4<f32>, c11: vec4<f32>,
  c12: vec4<f32>, c13: vec4<f32>, c14: vec4<f32>, c15: vec4<f32>,
}

// Quads 0..n4-1 of weight row wr (vec4 index), in groups of 4 (the last group's padding quads
// read past the row: the next row, or the zeros the host puts after the weights).
fn w_quads(wr: u32, n4: u32) -> Cols64 {
  var w: Cols64;
  w.c0 = wts4[wr];
  w.c1 = wts4[wr + 1u];
  w.c2 = wts4[wr + 2u];
  w.c3 = wts4[wr + 3u];
  if (n4 > 4u) {
    w.c4 = wts4[wr + 4u];
    w.c5 = wts4[wr + 5u];
    w.c6 = wts4[wr + 6u];
    w.c7 = wts4[wr + 7u];
  }
  if (n4 > 8u) {
    w.c8 = wts4[wr + 8u];
    w.c9 = wts4[wr + 9u];
    w.c10 = wts4[wr + 10u];
    w.c11 = wts4[wr + 11u];
  }
  if (n4 > 12u) {
    w.c12 = wts4[wr + 12u];
    w.c13 = wts4[wr + 13u];
    w.c14 = wts4[wr + 14u];
    w.c15 = wts4[wr + 15u];
  }
  return w;
}

// a += v * w over the quads in use.
fn cols_fma(a: ptr<function, Cols64>, v: vec4<f32>, w: Cols64, n4: u32) {
  (*a).c0 = fma(v, w.c0, (*a).c0);
  (*a).c1 = fma(v, w.c1, (*a).c1);
  (*a).c2 = fma(v, w.c2, (*a).c2);
  (*a).c3 = fma(v, w.c3, (*a).c3);
  if (n4 > 4u) {
    (*a).c4 = fma(v, w.c4, (*a).c4);
    (*a).c5 = fma(v, w.c5, (*a).c5);
    (*a).c6 = fma(v, w.c6, (*a).c6);
    (*a).c7 = fma(v, w.c7, (*a).c7);
  }
  if (n4 > 8u) {
    (*a).c8 = fma(v, w.c8, (*a).c8);
    (*a).c9 = fma(v, w.c9, (*a).c9);
    (*a).c10 = fma(v, w.c10, (*a).c10);
    (*a).c11 = fma(v, w.c11, (*a).c11);
  }
  if (n4 > 12u) {
    (*a).c12 = fma(v, w.c12, (*a).c12);
    (*a).c13 = fma(v, w.c13, (*a).c13);
    (*a).c14 = fma(v, w.c14, (*a).c14);
    (*a).c15 = fma(v, w.c15, (*a).c15);
  }
}

// Partial product of column quad `cq` (of n4) at (partial w, row r): partial w of column c
// is column w * 4 n4 + c of `h`. Quads at or past n4 were computed on padding and are dropped.
fn store_partial(w: u32, r: u32, cq: u32, n4: u32, v: vec4<f32>) {
  if (cq < n4) {
    let c = w * n4 * 4u + cq * 4u;
    h_set(c, r, v.x);
    h_set(c + 1u, r, v.y);
    h_set(c + 2u, r, v.z);
    h_set(c + 3u, r, v.w);
  }
}

// A layer of at most NARROW_MAX outputs: group g sums k over its quarter of the range for every
// row (lane r) and all columns, in 4, 8, 12 or 16 quads; then the 4 partials are summed in
// workgroup memory, each output by one invocation, in a fixed order.
fn narrow_layer(t: u32, z: u32, row0: u32, l: FusedLayer, last: bool) {
  let r = t % 32u;
  let g = t / 32u;
  let n4 = (l.n + 3u) / 4u;
  let ws4 = l.w_stride / 4u;
  let wb = (l.w_off + z * l.w_member) / 4u;
  let kq = (l.k + 3u) / 4u;
  let k_lo = min(g * kq, l.k);
  let k_hi = min(k_lo + kq, l.k);
  var a: Cols64;
  // the next k's weights and input are read while the current k's are multiplied
  var wn: Cols64;
  var vn = 0.0;
  if (k_lo < k_hi) {
    wn = w_quads(wb + k_lo * ws4, n4);
    vn = h_get(k_lo, r);
  }
  for (var kk = k_lo; kk < k_hi; kk++) {
    let w = wn;
    let v = vec4<f32>(vn);
    if (kk + 1u < k_hi) {
      wn = w_quads(wb + (kk + 1u) * ws4, n4);
      vn = h_get(kk + 1u, r);
    }
    cols_fma(&a, v, w, n4);
  }
  workgroupBarrier();
  store_partial(g, r, 0u, n4, a.c0);
  store_partial(g, r, 1u, n4, a.c1);
  store_partial(g, r, 2u, n4, a.c2);
  store_partial(g, r, 3u, n4, a.c3);
  store_partial(g, r, 4u, n4, a.c4);
  store_partial(g, r, 5u, n4, a.c5);
  store_partial(g, r, 6u, n4, a.c6);
  store_partial(g, r, 7u, n4, a.c7);
  store_partial(g, r, 8u, n4, a.c8);
  store_partial(g, r, 9u, n4, a.c9);
  store_partial(g, r, 10u, n4, a.c10);
  store_partial(g, r, 11u, n4, a.c11);
  store_partial(g, r, 12u, n4, a.c12);
  store_partial(g, r, 13u, n4, a.c13);
  store_partial(g, r, 14u, n4, a.c14);
  store_partial(g, r, 15u, n4, a.c15);
  workgroupBarrier();
  // partial 0 of (r, c) lies where the next layer reads its input, and only the invocation
  // summing (r, c) reads or writes it
  let part = n4 * 4u;
  for (var e = t; e < ROWS * l.n; e += INVOCATIONS) {
    let rr = e % ROWS;
    let c = e / ROWS;
    let s = ((h_get(c, rr) + h_get(c + part, rr)) + h_get(c + 2u * part, rr)) + h_get(c + 3u * part, rr);
    let o = emit(l, z, row0, last, rr, c, s);
    if (!last) {
      h_set(c, rr, o);
    }
  }
  workgroupBarrier();
}

@compute @workgroup_size(128, 1, 1)
fn mlp_fused(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let t = lid.x;
  let z = wid.y;
  let row0 = wid.x * ROWS;
  // the input tile, standardised (and clipped); zero past the batch
  let k0 = f.layer[0].k;
  let nb = z * f.in_member;
  for (var e = t; e < ROWS * k0; e += INVOCATIONS) {
    let r = e / k0;
    let c = e % k0;
    var v = 0.0;
    if (row0 + r < f.m) {
      v = x[(row0 + r) * f.x_stride + c];
      if ((f.flags & FLAG_IN_NORM) != 0u) {
        v = (v - wts[f.in_shift_off + nb + c]) * wts[f.in_scale_off + nb + c];
        if ((f.flags & FLAG_CLIP) != 0u) { v = clamp(v, -f.clip, f.clip); }
      }
    }
    h_set(c, r, v);
  }
  workgroupBarrier();
  for (var li = 0u; li < f.layers; li++) {
    let l = f.layer[li];
    let last = li + 1u == f.layers;
    if (l.n > NARROW_MAX) {
      wide_layer(t, z, row0, l, last);
    } else {
      narrow_layer(t, z, row0, l, last);
    }
  }
}

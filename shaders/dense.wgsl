// Dense layers of MLPs, batched over environments (rows) and ensemble members (z):
//   Y[z] = act( norm(X[z]) W[z] + b[z] ) * out_scale[z] + out_shift[z]
// X is row-major (rows x k), W row-major (k x n, rows w_stride apart: n rounded up to a
// multiple of 4, zero-padded), Y row-major (rows x n).
// Workgroup tile: 64 rows x 64 columns, k in steps of 16, staged in workgroup memory;
// each of the 16 x 16 invocations accumulates a 4 x 4 block in registers.

struct Dense {
  m: u32, k: u32, n: u32, act: u32,
  x_stride: u32, x_member: u32, y_stride: u32, y_member: u32,
  w_off: u32, w_member: u32, b_off: u32, b_member: u32,
  in_shift_off: u32, in_scale_off: u32, in_member: u32, flags: u32,
  out_scale_off: u32, out_shift_off: u32, out_member: u32, clip: f32,
  y_off: u32, w_stride: u32, _pad0: u32, _pad1: u32,
  _pad2: u32, _pad3: u32, _pad4: u32, _pad5: u32,
}

// FLAG_*: mlp.wgsl (prepended by the host)

@group(0) @binding(0) var<uniform> p: Dense;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
// the same buffer as `y`, for the vec4 stores of the kernels that write 4 consecutive columns
@group(0) @binding(6) var<storage, read_write> y4: array<vec4<f32>>;

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> a_tile: array<f32, 1024>; // [BK][BM]
var<workgroup> b_tile: array<f32, 1024>; // [BK][BN]

// expm1_ and activate: mlp.wgsl (prepended by the host)

// One input element of the tile: row gr, column gk of member z's input, standardised
// (and clipped) where the layer asks for it; zero outside the matrix.
fn load_x(gr: u32, gk: u32, xbase: u32, nbase: u32) -> f32 {
  if (gr >= p.m || gk >= p.k) { return 0.0; }
  var v = x[xbase + gr * p.x_stride + gk];
  if ((p.flags & FLAG_IN_NORM) != 0u) {
    v = (v - wts[p.in_shift_off + nbase + gk]) * wts[p.in_scale_off + nbase + gk];
    if ((p.flags & FLAG_CLIP) != 0u) { v = clamp(v, -p.clip, p.clip); }
  }
  return v;
}

// One weight of the tile; zero outside the matrix.
fn load_w(gk: u32, gc: u32, wbase: u32) -> f32 {
  if (gk >= p.k || gc >= p.n) { return 0.0; }
  return wts[wbase + gk * p.w_stride + gc];
}

// Where a workgroup's tile lies: member z, first row and column, the invocation's index in the
// workgroup (`width` invocations a row), and member z's offsets into the input, the weights and
// the input normalisation.
struct Origin { z: u32, row0: u32, col0: u32, tid: u32, xbase: u32, wbase: u32, nbase: u32 }

fn tile_origin(wid: vec3<u32>, lid: vec3<u32>, rows: u32, cols: u32, width: u32) -> Origin {
  let z = wid.z;
  return Origin(z, wid.y * rows, wid.x * cols, lid.y * width + lid.x,
    z * p.x_member, p.w_off + z * p.w_member, z * p.in_member);
}

// Element i (of 4) of an invocation's share of a 64 x 16 input tile or a 16 x 64 weight tile
// at k-step kt: its k and row (or column) within the tile, and its value.
struct TileElem { k: u32, rc: u32, v: f32 }

fn a_elem64(o: Origin, kt: u32, i: u32) -> TileElem {
  let e = o.tid + i * 256u;
  let r = e / BK;
  let kk = e % BK;
  return TileElem(kk, r, load_x(o.row0 + r, kt + kk, o.xbase, o.nbase));
}

fn b_elem64(o: Origin, kt: u32, i: u32) -> TileElem {
  let e = o.tid + i * 256u;
  let kk = e / BN;
  let c = e % BN;
  return TileElem(kk, c, load_w(kt + kk, o.col0 + c, o.wbase));
}

@compute @workgroup_size(16, 16, 1)
fn dense(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, BM, BN, 16u);
  var acc: array<f32, 16>; // zero-initialised (WGSL), only ever indexed by constants

  for (var kt = 0u; kt < p.k; kt += BK) {
    for (var i = 0u; i < 4u; i++) {
      let a = a_elem64(o, kt, i);
      a_tile[a.k * BM + a.rc] = a.v;
      let b = b_elem64(o, kt, i);
      b_tile[b.k * BN + b.rc] = b.v;
    }
    workgroupBarrier();
    for (var kk = 0u; kk < BK; kk++) {
      let ar = kk * BM + lid.y * 4u;
      let a0 = a_tile[ar];
      let a1 = a_tile[ar + 1u];
      let a2 = a_tile[ar + 2u];
      let a3 = a_tile[ar + 3u];
      let br = kk * BN + lid.x;
      let b0 = b_tile[br];
      let b1 = b_tile[br + 16u];
      let b2 = b_tile[br + 32u];
      let b3 = b_tile[br + 48u];
      acc[0] = fma(a0, b0, acc[0]); acc[1] = fma(a0, b1, acc[1]); acc[2] = fma(a0, b2, acc[2]); acc[3] = fma(a0, b3, acc[3]);
      acc[4] = fma(a1, b0, acc[4]); acc[5] = fma(a1, b1, acc[5]); acc[6] = fma(a1, b2, acc[6]); acc[7] = fma(a1, b3, acc[7]);
      acc[8] = fma(a2, b0, acc[8]); acc[9] = fma(a2, b1, acc[9]); acc[10] = fma(a2, b2, acc[10]); acc[11] = fma(a2, b3, acc[11]);
      acc[12] = fma(a3, b0, acc[12]); acc[13] = fma(a3, b1, acc[13]); acc[14] = fma(a3, b2, acc[14]); acc[15] = fma(a3, b3, acc[15]);
    }
    workgroupBarrier();
  }

  // written out with constant indices, so that `acc` is never indexed at run time (which
  // can keep a private array out of registers)
  let ob = out_bases(o.z);
  let r = o.row0 + lid.y * 4u;
  let c = o.col0 + lid.x;
  store_out(r, c, acc[0], ob);
  store_out(r, c + 16u, acc[1], ob);
  store_out(r, c + 32u, acc[2], ob);
  store_out(r, c + 48u, acc[3], ob);
  store_out(r + 1u, c, acc[4], ob);
  store_out(r + 1u, c + 16u, acc[5], ob);
  store_out(r + 1u, c + 32u, acc[6], ob);
  store_out(r + 1u, c + 48u, acc[7], ob);
  store_out(r + 2u, c, acc[8], ob);
  store_out(r + 2u, c + 16u, acc[9], ob);
  store_out(r + 2u, c + 32u, acc[10], ob);
  store_out(r + 2u, c + 48u, acc[11], ob);
  store_out(r + 3u, c, acc[12], ob);
  store_out(r + 3u, c + 16u, acc[13], ob);
  store_out(r + 3u, c + 32u, acc[14], ob);
  store_out(r + 3u, c + 48u, acc[15], ob);
}

// Member z's offsets into the output, the biases and the output affine map.
struct OutBases { y: u32, bias: u32, affine: u32 }

fn out_bases(z: u32) -> OutBases {
  return OutBases(p.y_off + z * p.y_member, p.b_off + z * p.b_member, z * p.out_member);
}

// Column gc's output from its sum v: bias, activation and the optional affine map.
fn out_value(gc: u32, v: f32, ob: OutBases) -> f32 {
  var o = activate(v + wts[ob.bias + gc]);
  if ((p.flags & FLAG_OUT_AFFINE) != 0u) {
    o = o * wts[p.out_scale_off + ob.affine + gc] + wts[p.out_shift_off + ob.affine + gc];
  }
  return o;
}

// One output element; nothing outside the matrix.
fn store_out(gr: u32, gc: u32, v: f32, ob: OutBases) {
  if (gr >= p.m || gc >= p.n) { return; }
  y[ob.y + gr * p.y_stride + gc] = out_value(gc, v, ob);
}

// The wide variant for layers of 128 or more outputs: a 128 x 128 workgroup tile, each
// invocation accumulating an 8 x 8 block in 16 vec4 registers (written out, so that no
// private array is indexed at run time), with vec4 reads of workgroup memory.
const WM: u32 = 128u;
const WN: u32 = 128u;
const WK: u32 = 16u;

// The A tile's rows are padded by one vec4 (33 per kk row): the loads below store 16
// consecutive kk of one row from 16 neighbouring invocations, which without the padding all
// fall into one memory bank (a 16-way conflict); with it at most 2 share a bank.
const WA_ROW: u32 = 33u;

// The 128 x 128 vec4 kernel's k-step and tile sets (1, or 2: each k-step stores the next one's
// tiles into the other set, one barrier a k-step instead of two). The host builds that kernel
// with VEC4_K = 8 and VEC4_SETS 1 or 2; every other kernel keeps these defaults, whose arrays
// its own tiles fit.
override VEC4_K: u32 = 16u;
override VEC4_SETS: u32 = 1u;
override WA_LEN: u32 = VEC4_SETS * VEC4_K * WA_ROW;
override WB_LEN: u32 = VEC4_SETS * VEC4_K * 32u;
var<workgroup> wa: array<vec4<f32>, WA_LEN>; // [VEC4_K][WM / 4 + 1]
var<workgroup> wb: array<vec4<f32>, WB_LEN>; // [VEC4_K][WN / 4]

// An invocation's 8 x 8 block of the wide kernels, as 16 vec4 fields (named, so that no
// private array is indexed at run time): row i, columns ca..ca+3 in ci0 and cb..cb+3 in ci1.
struct Block8x8 {
  c00: vec4<f32>, c01: vec4<f32>, c10: vec4<f32>, c11: vec4<f32>,
  c20: vec4<f32>, c21: vec4<f32>, c30: vec4<f32>, c31: vec4<f32>,
  c40: vec4<f32>, c41: vec4<f32>, c50: vec4<f32>, c51: vec4<f32>,
  c60: vec4<f32>, c61: vec4<f32>, c70: vec4<f32>, c71: vec4<f32>,
}

// The block's products over one k-step (`ksteps` k: 8 or 16, from tile k row k0) of the tiles
// in workgroup memory (wa transposed, padded rows; wb as it is), written out.
fn multiply_tile(acc: ptr<function, Block8x8>, lx: u32, ly: u32, ksteps: u32, k0: u32) {
  multiply_k(acc, lx, ly, k0 + 0u); multiply_k(acc, lx, ly, k0 + 1u); multiply_k(acc, lx, ly, k0 + 2u); multiply_k(acc, lx, ly, k0 + 3u);
  multiply_k(acc, lx, ly, k0 + 4u); multiply_k(acc, lx, ly, k0 + 5u); multiply_k(acc, lx, ly, k0 + 6u); multiply_k(acc, lx, ly, k0 + 7u);
  if (ksteps > 8u) {
    multiply_k(acc, lx, ly, k0 + 8u); multiply_k(acc, lx, ly, k0 + 9u); multiply_k(acc, lx, ly, k0 + 10u); multiply_k(acc, lx, ly, k0 + 11u);
    multiply_k(acc, lx, ly, k0 + 12u); multiply_k(acc, lx, ly, k0 + 13u); multiply_k(acc, lx, ly, k0 + 14u); multiply_k(acc, lx, ly, k0 + 15u);
  }
}

// One k (tile row kk) of that.
fn multiply_k(acc: ptr<function, Block8x8>, lx: u32, ly: u32, kk: u32) {
  fma8x8(acc, wa[kk * WA_ROW + ly * 2u], wa[kk * WA_ROW + ly * 2u + 1u], wb[kk * 32u + lx], wb[kk * 32u + 16u + lx]);
}

// One k of an 8 x 8 block: rows' values alo (rows 0-3) and ahi (4-7), columns' b0 and b1.
fn fma8x8(acc: ptr<function, Block8x8>, alo: vec4<f32>, ahi: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>) {
  (*acc).c00 = fma(vec4<f32>(alo.x), b0, (*acc).c00); (*acc).c01 = fma(vec4<f32>(alo.x), b1, (*acc).c01);
  (*acc).c10 = fma(vec4<f32>(alo.y), b0, (*acc).c10); (*acc).c11 = fma(vec4<f32>(alo.y), b1, (*acc).c11);
  (*acc).c20 = fma(vec4<f32>(alo.z), b0, (*acc).c20); (*acc).c21 = fma(vec4<f32>(alo.z), b1, (*acc).c21);
  (*acc).c30 = fma(vec4<f32>(alo.w), b0, (*acc).c30); (*acc).c31 = fma(vec4<f32>(alo.w), b1, (*acc).c31);
  (*acc).c40 = fma(vec4<f32>(ahi.x), b0, (*acc).c40); (*acc).c41 = fma(vec4<f32>(ahi.x), b1, (*acc).c41);
  (*acc).c50 = fma(vec4<f32>(ahi.y), b0, (*acc).c50); (*acc).c51 = fma(vec4<f32>(ahi.y), b1, (*acc).c51);
  (*acc).c60 = fma(vec4<f32>(ahi.z), b0, (*acc).c60); (*acc).c61 = fma(vec4<f32>(ahi.z), b1, (*acc).c61);
  (*acc).c70 = fma(vec4<f32>(ahi.w), b0, (*acc).c70); (*acc).c71 = fma(vec4<f32>(ahi.w), b1, (*acc).c71);
}

fn store_row(r: u32, ca: u32, cb: u32, lo: vec4<f32>, hi: vec4<f32>, ea: Epi4, eb: Epi4, ob: OutBases) {
  store_quad_e(r, ca, lo, ea, ob);
  store_quad_e(r, cb, hi, eb, ob);
}

fn store_block(r0: u32, ca: u32, cb: u32, z: u32, acc: ptr<function, Block8x8>) {
  let ob = out_bases(z);
  let ea = epi4(ca, ob);
  let eb = epi4(cb, ob);
  let c = *acc;
  store_row(r0 + 0u, ca, cb, c.c00, c.c01, ea, eb, ob);
  store_row(r0 + 1u, ca, cb, c.c10, c.c11, ea, eb, ob);
  store_row(r0 + 2u, ca, cb, c.c20, c.c21, ea, eb, ob);
  store_row(r0 + 3u, ca, cb, c.c30, c.c31, ea, eb, ob);
  store_row(r0 + 4u, ca, cb, c.c40, c.c41, ea, eb, ob);
  store_row(r0 + 5u, ca, cb, c.c50, c.c51, ea, eb, ob);
  store_row(r0 + 6u, ca, cb, c.c60, c.c61, ea, eb, ob);
  store_row(r0 + 7u, ca, cb, c.c70, c.c71, ea, eb, ob);
}

// Four consecutive k (from ka) of tile row r into the transposed A tile in `wa`, whose k rows
// are `stride` vec4s apart.
fn store_a_quad(ka: u32, stride: u32, r: u32, v: vec4<f32>) {
  let q = r / 4u;
  let c = r % 4u;
  wa[(ka + 0u) * stride + q][c] = v.x;
  wa[(ka + 1u) * stride + q][c] = v.y;
  wa[(ka + 2u) * stride + q][c] = v.z;
  wa[(ka + 3u) * stride + q][c] = v.w;
}

// The vec4 variant of the 128 x 128 kernel, for layers whose input rows and weight rows are
// whole vec4s (k, the input strides and the padded weight stride multiples of 4): every global
// read is a vec4, and the next k-step's tiles are read into registers while the current one is
// multiplied, so that the reads' latency hides behind the arithmetic.
@group(0) @binding(4) var<storage, read> wts4: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> x4: array<vec4<f32>>;

// Four consecutive inputs (gk a multiple of 4) of row gr, standardised where asked; zero
// outside the matrix.
fn load_x4(gr: u32, gk: u32, xbase: u32, nbase: u32) -> vec4<f32> {
  if (gr >= p.m || gk >= p.k) { return vec4<f32>(0.0); }
  var v = x4[(xbase + gr * p.x_stride + gk) / 4u];
  if ((p.flags & FLAG_IN_NORM) != 0u) {
    let s = p.in_shift_off + nbase + gk;
    let c = p.in_scale_off + nbase + gk;
    v = (v - vec4<f32>(wts[s], wts[s + 1u], wts[s + 2u], wts[s + 3u]))
      * vec4<f32>(wts[c], wts[c + 1u], wts[c + 2u], wts[c + 3u]);
    if ((p.flags & FLAG_CLIP) != 0u) { v = clamp(v, vec4<f32>(-p.clip), vec4<f32>(p.clip)); }
  }
  return v;
}

// Four consecutive weights (gc a multiple of 4) of row gk; zero outside the padded matrix.
fn load_w4(gk: u32, gc: u32, wbase: u32) -> vec4<f32> {
  if (gk >= p.k || gc >= p.w_stride) { return vec4<f32>(0.0); }
  return wts4[(wbase + gk * p.w_stride + gc) / 4u];
}

// One vec4 of each tile at k-step kt, for the vec4-prefetch kernels: A row ar at k quad aq,
// B row bk at column quad bq.
struct Quads { a: vec4<f32>, b: vec4<f32> }

fn load_quads(o: Origin, kt: u32, ar: u32, aq: u32, bk: u32, bq: u32) -> Quads {
  return Quads(load_x4(o.row0 + ar, kt + aq * 4u, o.xbase, o.nbase), load_w4(kt + bk, o.col0 + bq * 4u, o.wbase));
}

// Which vec4s of the tiles an invocation of the 128 x 128 vec4 kernels reads at a k-step of
// `ksteps` k: with 16, A rows ar0 and ar0 + 64 at k quad aq, B rows bk0 and bk0 + 8 at column
// quad bq; with 8, A row ar0 and B row bk0 only.
struct Reads128 { ar0: u32, aq: u32, bk0: u32, bq: u32 }

fn reads128(tid: u32, ksteps: u32) -> Reads128 {
  let quads = ksteps / 4u;
  return Reads128(tid / quads, tid % quads, tid / 32u, tid % 32u);
}

// Those vec4s at k-step kt (the second pair zero with 8 k).
struct Quads2 { q0: Quads, q1: Quads }

fn load_quads128(o: Origin, kt: u32, r: Reads128, ksteps: u32) -> Quads2 {
  let q0 = load_quads(o, kt, r.ar0, r.aq, r.bk0, r.bq);
  if (ksteps <= 8u) { return Quads2(q0, Quads(vec4<f32>(0.0), vec4<f32>(0.0))); }
  return Quads2(q0, load_quads(o, kt, r.ar0 + 64u, r.aq, r.bk0 + 8u, r.bq));
}

// One k-step's tiles (read into `q`) into workgroup memory from tile k row k0: A transposed
// ([k][row]), B as it is ([k][column quad]).
fn store_tiles128(q: Quads2, r: Reads128, k0: u32) {
  store_a_quad(k0 + r.aq * 4u, WA_ROW, r.ar0, q.q0.a);
  wb[(k0 + r.bk0) * 32u + r.bq] = q.q0.b;
  if (VEC4_K > 8u) {
    store_a_quad(k0 + r.aq * 4u, WA_ROW, r.ar0 + 64u, q.q1.a);
    wb[(k0 + r.bk0 + 8u) * 32u + r.bq] = q.q1.b;
  }
}

@compute @workgroup_size(16, 16, 1)
fn dense_vec4(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, WM, WN, 16u);
  var acc: Block8x8; // zero-initialised (WGSL)
  vec4_products(&acc, o, lid);
  store_block(o.row0 + lid.y * 8u, o.col0 + lid.x * 4u, o.col0 + 64u + lid.x * 4u, o.z, &acc);
}

// The vec4 kernels' products over the whole k range into the invocation's 8 x 8 block; every
// invocation's last reads of the tiles are behind a barrier when it returns.
fn vec4_products(acc: ptr<function, Block8x8>, o: Origin, lid: vec3<u32>) {
  let r = reads128(o.tid, VEC4_K);
  var q = load_quads128(o, 0u, r, VEC4_K);

  if (VEC4_SETS == 2u) {
    store_tiles128(q, r, 0u);
    workgroupBarrier();
  }
  var ts = 0u; // with two sets: the one this k-step reads
  for (var kt = 0u; kt < p.k; kt += VEC4_K) {
    let kn = kt + VEC4_K;
    if (VEC4_SETS == 2u) {
      if (kn < p.k) {
        q = load_quads128(o, kn, r, VEC4_K);
      }
      multiply_tile(acc, lid.x, lid.y, VEC4_K, ts * VEC4_K);
      // the other set was last read before the previous barrier
      if (kn < p.k) {
        store_tiles128(q, r, (1u - ts) * VEC4_K);
      }
      workgroupBarrier();
      ts = 1u - ts;
      continue;
    }
    store_tiles128(q, r, 0u);
    workgroupBarrier();
    if (kn < p.k) {
      q = load_quads128(o, kn, r, VEC4_K);
    }
    multiply_tile(acc, lid.x, lid.y, VEC4_K, 0u);
    workgroupBarrier();
  }
}

// The 64 x 64 tile kernel with vec4 reads of workgroup memory: each invocation accumulates 4
// rows x 4 consecutive columns, so that one k-step costs two vec4 reads per 16 products
// instead of eight scalar reads. Any layer shape (the global reads stay scalar).
// Their tiles live in the wide kernels' workgroup arrays: A as [BK][BM / 4 + 1] in `wa`, B as
// [BK][BN / 4] in `wb`.
const S4_ROW: u32 = 17u; // A tile rows padded by one vec4 against bank conflicts

// The output map of columns c..c+3 (c a multiple of 4), read once for all of an invocation's
// rows: the biases, and the affine map's scale and shift (1 and 0 without FLAG_OUT_AFFINE).
// Only for FLAG_OUT_VEC4 layers (n a multiple of 4: the four columns are in the layer or all
// past it); other layers' stores read their own (`store_quad`).
struct Epi4 { bias: vec4<f32>, scale: vec4<f32>, shift: vec4<f32> }

fn epi4(c: u32, ob: OutBases) -> Epi4 {
  var e = Epi4(vec4<f32>(0.0), vec4<f32>(1.0), vec4<f32>(0.0));
  if ((p.flags & FLAG_OUT_VEC4) == 0u || c >= p.n) { return e; }
  let b = ob.bias + c;
  e.bias = vec4<f32>(wts[b], wts[b + 1u], wts[b + 2u], wts[b + 3u]);
  if ((p.flags & FLAG_OUT_AFFINE) != 0u) {
    let s = p.out_scale_off + ob.affine + c;
    let t = p.out_shift_off + ob.affine + c;
    e.scale = vec4<f32>(wts[s], wts[s + 1u], wts[s + 2u], wts[s + 3u]);
    e.shift = vec4<f32>(wts[t], wts[t + 1u], wts[t + 2u], wts[t + 3u]);
  }
  return e;
}

// Four consecutive outputs from column c (a multiple of 4), the columns' output map already
// read (`epi4`): one vec4 store where the output's rows and offsets are whole vec4s, else four.
fn store_quad_e(r: u32, c: u32, v: vec4<f32>, e: Epi4, ob: OutBases) {
  if ((p.flags & FLAG_OUT_VEC4) != 0u) {
    if (r < p.m && c < p.n) {
      let u = v + e.bias;
      let a = vec4<f32>(activate(u.x), activate(u.y), activate(u.z), activate(u.w));
      y4[(ob.y + r * p.y_stride + c) / 4u] = a * e.scale + e.shift;
    }
    return;
  }
  store_quad(r, c, v, ob);
}

// Four consecutive outputs from column c, each stored alone (layers whose output rows or
// offsets are not whole vec4s).
fn store_quad(r: u32, c: u32, v: vec4<f32>, ob: OutBases) {
  store_out(r, c + 0u, v.x, ob);
  store_out(r, c + 1u, v.y, ob);
  store_out(r, c + 2u, v.z, ob);
  store_out(r, c + 3u, v.w, ob);
}

// An invocation's 4 x 4 block of the small4 kernels: rows r..r+3, columns c..c+3.
struct Block4x4 { c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32> }

// The block's products over one k-step (`ksteps` k, from tile k row `k0`) of the tiles in
// workgroup memory: the transposed A tile's k rows `a_stride` vec4s apart in `wa`, the B tile's
// `b_stride` in `wb`.
fn multiply_tile4(acc: ptr<function, Block4x4>, lx: u32, ly: u32, k0: u32, ksteps: u32, a_stride: u32, b_stride: u32) {
  for (var kk = k0; kk < k0 + ksteps; kk++) {
    multiply_k4(acc, wa[kk * a_stride + ly], wb[kk * b_stride + lx]);
  }
}

// One k of a 4 x 4 block: the rows' values a, the columns' b.
fn multiply_k4(acc: ptr<function, Block4x4>, a: vec4<f32>, b: vec4<f32>) {
  (*acc).c0 = fma(vec4<f32>(a.x), b, (*acc).c0);
  (*acc).c1 = fma(vec4<f32>(a.y), b, (*acc).c1);
  (*acc).c2 = fma(vec4<f32>(a.z), b, (*acc).c2);
  (*acc).c3 = fma(vec4<f32>(a.w), b, (*acc).c3);
}

fn store_block4(o: Origin, lx: u32, ly: u32, acc: ptr<function, Block4x4>) {
  let ob = out_bases(o.z);
  let r = o.row0 + ly * 4u;
  let c = o.col0 + lx * 4u;
  let v = *acc;
  let e = epi4(c, ob);
  store_quad_e(r, c, v.c0, e, ob);
  store_quad_e(r + 1u, c, v.c1, e, ob);
  store_quad_e(r + 2u, c, v.c2, e, ob);
  store_quad_e(r + 3u, c, v.c3, e, ob);
}

@compute @workgroup_size(16, 16, 1)
fn dense_small4(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, BM, BN, 16u);
  var acc: Block4x4; // zero-initialised (WGSL)
  for (var kt = 0u; kt < p.k; kt += BK) {
    for (var i = 0u; i < 4u; i++) {
      let a = a_elem64(o, kt, i);
      wa[a.k * S4_ROW + a.rc / 4u][a.rc % 4u] = a.v;
      let b = b_elem64(o, kt, i);
      wb[b.k * 16u + b.rc / 4u][b.rc % 4u] = b.v;
    }
    workgroupBarrier();
    multiply_tile4(&acc, lid.x, lid.y, 0u, BK, S4_ROW, 16u);
    workgroupBarrier();
  }
  store_block4(o, lid.x, lid.y, &acc);
}

// The small4 kernel for layers whose input rows and weight rows are whole vec4s (as the vec4
// kernel): one vec4 of each tile per invocation and k-step, the next k-step's read into
// registers while the current one is multiplied.
@compute @workgroup_size(16, 16, 1)
fn dense_small4v(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, BM, BN, 16u);
  // this invocation's vec4s: A row ar at k quad aq, B row bk at column quad bq
  let ar = o.tid / 4u;
  let aq = o.tid % 4u;
  let bk = o.tid / 16u;
  let bq = o.tid % 16u;
  var q = load_quads(o, 0u, ar, aq, bk, bq);
  var acc: Block4x4; // zero-initialised (WGSL)
  for (var kt = 0u; kt < p.k; kt += BK) {
    // A is stored transposed ([k][row quad][row % 4]), B as it is ([k][column quad])
    store_a_quad(aq * 4u, S4_ROW, ar, q.a);
    wb[bk * 16u + bq] = q.b;
    workgroupBarrier();
    let kn = kt + BK;
    if (kn < p.k) {
      q = load_quads(o, kn, ar, aq, bk, bq);
    }
    multiply_tile4(&acc, lid.x, lid.y, 0u, BK, S4_ROW, 16u);
    workgroupBarrier();
  }
  store_block4(o, lid.x, lid.y, &acc);
}

// Its tiles live in the wide kernels' arrays: A as [NK][NM / 4 + 1] in `wa`, B as [NK][NN / 4]
// in `wb`.

// The split-k kernel for layers bound by latency (few rows, or few outputs), whose input rows
// and weight rows are whole vec4s: a 16 x 64 tile whose k range is split over 4 groups of 64
// invocations (z). Each invocation accumulates 4 rows x 4 consecutive columns over its group's
// quarter of k, in steps of 8, with vec4 global reads and the next step's read into registers
// while the current one is multiplied; the four partial blocks are then summed in workgroup
// memory. Four times the workgroups of a 64 x 64 tile kernel and a quarter of the k-steps each.
const KM: u32 = 16u;
const KN: u32 = 64u;
const KK: u32 = 8u;
const KA_ROW: u32 = 5u; // A tile k rows: 4 row quads, padded by one
// Group g's tiles live in the wide kernels' arrays: A as [KK][KA_ROW] from wa[g * KK * KA_ROW],
// B as [KK][KN / 4] from wb[g * KK * 16].

@compute @workgroup_size(16, 4, 4)
fn dense_splitk(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, KM, KN, 16u); // tid: the invocation within its k group
  let g = lid.z;
  // k per group, whole steps; every group runs the same number of steps (the barriers stay in
  // uniform control flow), reads past k being zeros
  let steps = (p.k + 4u * KK - 1u) / (4u * KK);
  let k0 = g * steps * KK;
  // this invocation's vec4s: A row ar at k quad aq (the first 32), B rows bk and bk + 4 at
  // column quad bq
  let ar = o.tid / 2u;
  let aq = o.tid % 2u;
  let bk = o.tid / 16u;
  let bq = o.tid % 16u;
  let reads_a = o.tid < 32u;
  var qa = vec4<f32>(0.0);
  if (reads_a) { qa = load_x4(o.row0 + ar, k0 + aq * 4u, o.xbase, o.nbase); }
  var qb0 = load_w4(k0 + bk, o.col0 + bq * 4u, o.wbase);
  var qb1 = load_w4(k0 + bk + 4u, o.col0 + bq * 4u, o.wbase);
  var acc: Block4x4; // zero-initialised (WGSL)
  for (var s = 0u; s < steps; s++) {
    if (reads_a) { store_a_quad(g * KK + aq * 4u, KA_ROW, ar, qa); }
    wb[(g * KK + bk) * 16u + bq] = qb0;
    wb[(g * KK + bk + 4u) * 16u + bq] = qb1;
    workgroupBarrier();
    let kn = k0 + (s + 1u) * KK;
    if (s + 1u < steps) {
      if (reads_a) { qa = load_x4(o.row0 + ar, kn + aq * 4u, o.xbase, o.nbase); }
      qb0 = load_w4(kn + bk, o.col0 + bq * 4u, o.wbase);
      qb1 = load_w4(kn + bk + 4u, o.col0 + bq * 4u, o.wbase);
    }
    multiply_tile4(&acc, lid.x, lid.y, g * KK, KK, KA_ROW, 16u);
    workgroupBarrier();
  }
  // groups 1..3 leave their blocks in the tile arrays (rows 0-1 in wa, 2-3 in wb); group 0
  // adds them and writes the tile
  if (g > 0u) {
    let e = ((g - 1u) * 64u + o.tid) * 2u;
    wa[e] = acc.c0;
    wa[e + 1u] = acc.c1;
    wb[e] = acc.c2;
    wb[e + 1u] = acc.c3;
  }
  workgroupBarrier();
  if (g == 0u) {
    for (var h = 0u; h < 3u; h++) {
      let e = (h * 64u + o.tid) * 2u;
      acc.c0 += wa[e];
      acc.c1 += wa[e + 1u];
      acc.c2 += wb[e];
      acc.c3 += wb[e + 1u];
    }
    store_block4(o, lid.x, lid.y, &acc);
  }
}

// The 128 x 128 vec4 kernel with two sets of tiles in workgroup memory: each k-step multiplies
// one tile set while the next k-step's tiles (read into registers during the multiply) are stored
// into the other, so that one barrier a k-step suffices (the vec4 kernel needs two). The A tile
// is unpadded ([WK][WM / 4] vec4s per tile set); instead its row quads are permuted per k (an XOR
// with an even mask, which keeps each invocation's two quads adjacent), so that the transposing
// stores of a warp fall into 32 distinct banks.
const DB_SET: u32 = 512u; // vec4s per tile set: 16 k x 32 quads
var<workgroup> da: array<vec4<f32>, 1024>;
var<workgroup> db: array<vec4<f32>, 1024>;

// Row quad q of the A tile at k (kk within the step) in tile set `ts`.
fn da_at(ts: u32, kk: u32, q: u32) -> u32 {
  return ts * DB_SET + kk * 32u + (q ^ ((kk >> 1u) & 6u));
}

// Four consecutive k (from ka) of tile row r into tile set `ts` of the A tile.
fn db_store_a(ts: u32, ka: u32, r: u32, v: vec4<f32>) {
  let q = r / 4u;
  let c = r % 4u;
  da[da_at(ts, ka, q)][c] = v.x;
  da[da_at(ts, ka + 1u, q)][c] = v.y;
  da[da_at(ts, ka + 2u, q)][c] = v.z;
  da[da_at(ts, ka + 3u, q)][c] = v.w;
}

// An invocation's tile reads of one k-step into tile set `ts`.
fn db_store(ts: u32, r: Reads128, q: Quads2) {
  db_store_a(ts, r.aq * 4u, r.ar0, q.q0.a);
  db_store_a(ts, r.aq * 4u, r.ar0 + 64u, q.q1.a);
  db[ts * DB_SET + r.bk0 * 32u + r.bq] = q.q0.b;
  db[ts * DB_SET + (r.bk0 + 8u) * 32u + r.bq] = q.q1.b;
}

@compute @workgroup_size(16, 16, 1)
fn dense_vec4db(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, WM, WN, 16u);
  let r = reads128(o.tid, WK);
  var q = load_quads128(o, 0u, r, WK);
  db_store(0u, r, q);
  workgroupBarrier();
  var acc: Block8x8; // zero-initialised (WGSL)
  var ts = 0u;
  for (var kt = 0u; kt < p.k; kt += WK) {
    let kn = kt + WK;
    if (kn < p.k) {
      q = load_quads128(o, kn, r, WK);
    }
    for (var kk = 0u; kk < WK; kk++) {
      let a = da_at(ts, kk, lid.y * 2u);
      let b = ts * DB_SET + kk * 32u + lid.x;
      fma8x8(&acc, da[a], da[a + 1u], db[b], db[b + 16u]);
    }
    // the other tile set was last read before the previous barrier
    if (kn < p.k) {
      db_store(1u - ts, r, q);
    }
    workgroupBarrier();
    ts = 1u - ts;
  }
  store_block(o.row0 + lid.y * 8u, o.col0 + lid.x * 4u, o.col0 + 64u + lid.x * 4u, o.z, &acc);
}


// Dense layers of MLPs, batched over environments (rows) and ensemble members (z):
//   Y[z] = act( norm(X[z]) W[z] + b[z] ) * out_scale[z] + out_shift[z]
// X is row-major (rows x k), W row-major (k x n), Y row-major (rows x n).
// Workgroup tile: 64 rows x 64 columns, k in steps of 16, staged in workgroup memory;
// each of the 16 x 16 invocations accumulates a 4 x 4 block in registers.

struct Dense {
  m: u32, k: u32, n: u32, act: u32,
  x_stride: u32, x_member: u32, y_stride: u32, y_member: u32,
  w_off: u32, w_member: u32, b_off: u32, b_member: u32,
  in_shift_off: u32, in_scale_off: u32, in_member: u32, flags: u32,
  out_scale_off: u32, out_shift_off: u32, out_member: u32, clip: f32,
  y_off: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

const FLAG_IN_NORM: u32 = 1u;
const FLAG_OUT_AFFINE: u32 = 2u;
const FLAG_CLIP: u32 = 4u;

@group(0) @binding(0) var<uniform> p: Dense;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> a_tile: array<f32, 1024>; // [BK][BM]
var<workgroup> b_tile: array<f32, 1024>; // [BK][BN]

fn expm1_(v: f32) -> f32 {
  if (abs(v) < 0.01) {
    return v * (1.0 + v * (0.5 + v * (1.0 / 6.0)));
  }
  return exp(v) - 1.0;
}

fn activate(v: f32, a: u32) -> f32 {
  switch a {
    case 1u: { return max(v, 0.0); }
    case 2u: { if (v > 0.0) { return v; } return expm1_(v); }
    case 3u: { return v / (1.0 + exp(-v)); }
    case 4u: { return tanh(clamp(v, -15.0, 15.0)); }
    default: { return v; }
  }
}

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
  return wts[wbase + gk * p.n + gc];
}

@compute @workgroup_size(16, 16, 1)
fn dense(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let z = wid.z;
  let row0 = wid.y * BM;
  let col0 = wid.x * BN;
  let tid = lid.y * 16u + lid.x;
  let xbase = z * p.x_member;
  let wbase = p.w_off + z * p.w_member;
  let nbase = z * p.in_member;
  var acc: array<f32, 16>; // zero-initialised (WGSL), only ever indexed by constants

  for (var kt = 0u; kt < p.k; kt += BK) {
    for (var i = 0u; i < 4u; i++) {
      let e = tid + i * 256u;
      let r = e / BK;
      let kk = e % BK;
      let v = load_x(row0 + r, kt + kk, xbase, nbase);
      a_tile[kk * BM + r] = v;
    }
    for (var i = 0u; i < 4u; i++) {
      let e = tid + i * 256u;
      let kk = e / BN;
      let c = e % BN;
      let v = load_w(kt + kk, col0 + c, wbase);
      b_tile[kk * BN + c] = v;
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
  let ybase = p.y_off + z * p.y_member;
  let bbase = p.b_off + z * p.b_member;
  let obase = z * p.out_member;
  let r = row0 + lid.y * 4u;
  let c = col0 + lid.x;
  store_out(r, c, acc[0], ybase, bbase, obase);
  store_out(r, c + 16u, acc[1], ybase, bbase, obase);
  store_out(r, c + 32u, acc[2], ybase, bbase, obase);
  store_out(r, c + 48u, acc[3], ybase, bbase, obase);
  store_out(r + 1u, c, acc[4], ybase, bbase, obase);
  store_out(r + 1u, c + 16u, acc[5], ybase, bbase, obase);
  store_out(r + 1u, c + 32u, acc[6], ybase, bbase, obase);
  store_out(r + 1u, c + 48u, acc[7], ybase, bbase, obase);
  store_out(r + 2u, c, acc[8], ybase, bbase, obase);
  store_out(r + 2u, c + 16u, acc[9], ybase, bbase, obase);
  store_out(r + 2u, c + 32u, acc[10], ybase, bbase, obase);
  store_out(r + 2u, c + 48u, acc[11], ybase, bbase, obase);
  store_out(r + 3u, c, acc[12], ybase, bbase, obase);
  store_out(r + 3u, c + 16u, acc[13], ybase, bbase, obase);
  store_out(r + 3u, c + 32u, acc[14], ybase, bbase, obase);
  store_out(r + 3u, c + 48u, acc[15], ybase, bbase, obase);
}

// One output element: bias, activation and the optional affine map; nothing outside the matrix.
fn store_out(gr: u32, gc: u32, v: f32, ybase: u32, bbase: u32, obase: u32) {
  if (gr >= p.m || gc >= p.n) { return; }
  var o = activate(v + wts[bbase + gc], p.act);
  if ((p.flags & FLAG_OUT_AFFINE) != 0u) {
    o = o * wts[p.out_scale_off + obase + gc] + wts[p.out_shift_off + obase + gc];
  }
  y[ybase + gr * p.y_stride + gc] = o;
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
var<workgroup> wa: array<vec4<f32>, 528>; // [WK][WM / 4 + 1]
var<workgroup> wb: array<vec4<f32>, 512>; // [WK][WN / 4]

@compute @workgroup_size(16, 16, 1)
fn dense_wide(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let z = wid.z;
  let row0 = wid.y * WM;
  let col0 = wid.x * WN;
  let tid = lid.y * 16u + lid.x;
  let xbase = z * p.x_member;
  let wbase = p.w_off + z * p.w_member;
  let nbase = z * p.in_member;
  var c00 = vec4<f32>(0.0); var c01 = vec4<f32>(0.0);
  var c10 = vec4<f32>(0.0); var c11 = vec4<f32>(0.0);
  var c20 = vec4<f32>(0.0); var c21 = vec4<f32>(0.0);
  var c30 = vec4<f32>(0.0); var c31 = vec4<f32>(0.0);
  var c40 = vec4<f32>(0.0); var c41 = vec4<f32>(0.0);
  var c50 = vec4<f32>(0.0); var c51 = vec4<f32>(0.0);
  var c60 = vec4<f32>(0.0); var c61 = vec4<f32>(0.0);
  var c70 = vec4<f32>(0.0); var c71 = vec4<f32>(0.0);

  for (var kt = 0u; kt < p.k; kt += WK) {
    for (var i = 0u; i < 8u; i++) {
      let e = tid + i * 256u;
      let r = e / WK;
      let kk = e % WK;
      let v = load_x(row0 + r, kt + kk, xbase, nbase);
      wa[kk * WA_ROW + r / 4u][r % 4u] = v;
    }
    for (var i = 0u; i < 8u; i++) {
      let e = tid + i * 256u;
      let kk = e / WN;
      let c = e % WN;
      let v = load_w(kt + kk, col0 + c, wbase);
      wb[kk * 32u + c / 4u][c % 4u] = v;
    }
    workgroupBarrier();
    for (var kk = 0u; kk < WK; kk++) {
      let alo = wa[kk * WA_ROW + lid.y * 2u];
      let ahi = wa[kk * WA_ROW + lid.y * 2u + 1u];
      let b0 = wb[kk * 32u + lid.x];
      let b1 = wb[kk * 32u + 16u + lid.x];
      c00 = fma(vec4<f32>(alo.x), b0, c00); c01 = fma(vec4<f32>(alo.x), b1, c01);
      c10 = fma(vec4<f32>(alo.y), b0, c10); c11 = fma(vec4<f32>(alo.y), b1, c11);
      c20 = fma(vec4<f32>(alo.z), b0, c20); c21 = fma(vec4<f32>(alo.z), b1, c21);
      c30 = fma(vec4<f32>(alo.w), b0, c30); c31 = fma(vec4<f32>(alo.w), b1, c31);
      c40 = fma(vec4<f32>(ahi.x), b0, c40); c41 = fma(vec4<f32>(ahi.x), b1, c41);
      c50 = fma(vec4<f32>(ahi.y), b0, c50); c51 = fma(vec4<f32>(ahi.y), b1, c51);
      c60 = fma(vec4<f32>(ahi.z), b0, c60); c61 = fma(vec4<f32>(ahi.z), b1, c61);
      c70 = fma(vec4<f32>(ahi.w), b0, c70); c71 = fma(vec4<f32>(ahi.w), b1, c71);
    }
    workgroupBarrier();
  }

  let ybase = p.y_off + z * p.y_member;
  let bbase = p.b_off + z * p.b_member;
  let obase = z * p.out_member;
  let r0 = row0 + lid.y * 8u;
  let ca = col0 + lid.x * 4u;
  let cb = col0 + 64u + lid.x * 4u;
  store_out(r0 + 0u, ca + 0u, c00.x, ybase, bbase, obase);
  store_out(r0 + 0u, ca + 1u, c00.y, ybase, bbase, obase);
  store_out(r0 + 0u, ca + 2u, c00.z, ybase, bbase, obase);
  store_out(r0 + 0u, ca + 3u, c00.w, ybase, bbase, obase);
  store_out(r0 + 0u, cb + 0u, c01.x, ybase, bbase, obase);
  store_out(r0 + 0u, cb + 1u, c01.y, ybase, bbase, obase);
  store_out(r0 + 0u, cb + 2u, c01.z, ybase, bbase, obase);
  store_out(r0 + 0u, cb + 3u, c01.w, ybase, bbase, obase);
  store_out(r0 + 1u, ca + 0u, c10.x, ybase, bbase, obase);
  store_out(r0 + 1u, ca + 1u, c10.y, ybase, bbase, obase);
  store_out(r0 + 1u, ca + 2u, c10.z, ybase, bbase, obase);
  store_out(r0 + 1u, ca + 3u, c10.w, ybase, bbase, obase);
  store_out(r0 + 1u, cb + 0u, c11.x, ybase, bbase, obase);
  store_out(r0 + 1u, cb + 1u, c11.y, ybase, bbase, obase);
  store_out(r0 + 1u, cb + 2u, c11.z, ybase, bbase, obase);
  store_out(r0 + 1u, cb + 3u, c11.w, ybase, bbase, obase);
  store_out(r0 + 2u, ca + 0u, c20.x, ybase, bbase, obase);
  store_out(r0 + 2u, ca + 1u, c20.y, ybase, bbase, obase);
  store_out(r0 + 2u, ca + 2u, c20.z, ybase, bbase, obase);
  store_out(r0 + 2u, ca + 3u, c20.w, ybase, bbase, obase);
  store_out(r0 + 2u, cb + 0u, c21.x, ybase, bbase, obase);
  store_out(r0 + 2u, cb + 1u, c21.y, ybase, bbase, obase);
  store_out(r0 + 2u, cb + 2u, c21.z, ybase, bbase, obase);
  store_out(r0 + 2u, cb + 3u, c21.w, ybase, bbase, obase);
  store_out(r0 + 3u, ca + 0u, c30.x, ybase, bbase, obase);
  store_out(r0 + 3u, ca + 1u, c30.y, ybase, bbase, obase);
  store_out(r0 + 3u, ca + 2u, c30.z, ybase, bbase, obase);
  store_out(r0 + 3u, ca + 3u, c30.w, ybase, bbase, obase);
  store_out(r0 + 3u, cb + 0u, c31.x, ybase, bbase, obase);
  store_out(r0 + 3u, cb + 1u, c31.y, ybase, bbase, obase);
  store_out(r0 + 3u, cb + 2u, c31.z, ybase, bbase, obase);
  store_out(r0 + 3u, cb + 3u, c31.w, ybase, bbase, obase);
  store_out(r0 + 4u, ca + 0u, c40.x, ybase, bbase, obase);
  store_out(r0 + 4u, ca + 1u, c40.y, ybase, bbase, obase);
  store_out(r0 + 4u, ca + 2u, c40.z, ybase, bbase, obase);
  store_out(r0 + 4u, ca + 3u, c40.w, ybase, bbase, obase);
  store_out(r0 + 4u, cb + 0u, c41.x, ybase, bbase, obase);
  store_out(r0 + 4u, cb + 1u, c41.y, ybase, bbase, obase);
  store_out(r0 + 4u, cb + 2u, c41.z, ybase, bbase, obase);
  store_out(r0 + 4u, cb + 3u, c41.w, ybase, bbase, obase);
  store_out(r0 + 5u, ca + 0u, c50.x, ybase, bbase, obase);
  store_out(r0 + 5u, ca + 1u, c50.y, ybase, bbase, obase);
  store_out(r0 + 5u, ca + 2u, c50.z, ybase, bbase, obase);
  store_out(r0 + 5u, ca + 3u, c50.w, ybase, bbase, obase);
  store_out(r0 + 5u, cb + 0u, c51.x, ybase, bbase, obase);
  store_out(r0 + 5u, cb + 1u, c51.y, ybase, bbase, obase);
  store_out(r0 + 5u, cb + 2u, c51.z, ybase, bbase, obase);
  store_out(r0 + 5u, cb + 3u, c51.w, ybase, bbase, obase);
  store_out(r0 + 6u, ca + 0u, c60.x, ybase, bbase, obase);
  store_out(r0 + 6u, ca + 1u, c60.y, ybase, bbase, obase);
  store_out(r0 + 6u, ca + 2u, c60.z, ybase, bbase, obase);
  store_out(r0 + 6u, ca + 3u, c60.w, ybase, bbase, obase);
  store_out(r0 + 6u, cb + 0u, c61.x, ybase, bbase, obase);
  store_out(r0 + 6u, cb + 1u, c61.y, ybase, bbase, obase);
  store_out(r0 + 6u, cb + 2u, c61.z, ybase, bbase, obase);
  store_out(r0 + 6u, cb + 3u, c61.w, ybase, bbase, obase);
  store_out(r0 + 7u, ca + 0u, c70.x, ybase, bbase, obase);
  store_out(r0 + 7u, ca + 1u, c70.y, ybase, bbase, obase);
  store_out(r0 + 7u, ca + 2u, c70.z, ybase, bbase, obase);
  store_out(r0 + 7u, ca + 3u, c70.w, ybase, bbase, obase);
  store_out(r0 + 7u, cb + 0u, c71.x, ybase, bbase, obase);
  store_out(r0 + 7u, cb + 1u, c71.y, ybase, bbase, obase);
  store_out(r0 + 7u, cb + 2u, c71.z, ybase, bbase, obase);
  store_out(r0 + 7u, cb + 3u, c71.w, ybase, bbase, obase);
}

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

@compute @workgroup_size(16, 16, 1)
fn dense(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let z = wid.z;
  let row0 = wid.y * BM;
  let col0 = wid.x * BN;
  let tid = lid.y * 16u + lid.x;
  let xbase = z * p.x_member;
  let wbase = p.w_off + z * p.w_member;
  let nbase = z * p.in_member;
  var acc: array<f32, 16>;
  for (var i = 0u; i < 16u; i++) { acc[i] = 0.0; }

  for (var kt = 0u; kt < p.k; kt += BK) {
    for (var i = 0u; i < 4u; i++) {
      let e = tid + i * 256u;
      let r = e / BK;
      let kk = e % BK;
      let gr = row0 + r;
      let gk = kt + kk;
      var v = 0.0;
      if (gr < p.m && gk < p.k) {
        v = x[xbase + gr * p.x_stride + gk];
        if ((p.flags & FLAG_IN_NORM) != 0u) {
          v = (v - wts[p.in_shift_off + nbase + gk]) * wts[p.in_scale_off + nbase + gk];
          if ((p.flags & FLAG_CLIP) != 0u) { v = clamp(v, -p.clip, p.clip); }
        }
      }
      a_tile[kk * BM + r] = v;
    }
    for (var i = 0u; i < 4u; i++) {
      let e = tid + i * 256u;
      let kk = e / BN;
      let c = e % BN;
      let gk = kt + kk;
      let gc = col0 + c;
      var v = 0.0;
      if (gk < p.k && gc < p.n) { v = wts[wbase + gk * p.n + gc]; }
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

  let ybase = p.y_off + z * p.y_member;
  let bbase = p.b_off + z * p.b_member;
  let obase = z * p.out_member;
  for (var i = 0u; i < 4u; i++) {
    let gr = row0 + lid.y * 4u + i;
    if (gr >= p.m) { continue; }
    for (var j = 0u; j < 4u; j++) {
      let gc = col0 + lid.x + j * 16u;
      if (gc >= p.n) { continue; }
      var v = activate(acc[i * 4u + j] + wts[bbase + gc], p.act);
      if ((p.flags & FLAG_OUT_AFFINE) != 0u) {
        v = v * wts[p.out_scale_off + obase + gc] + wts[p.out_shift_off + obase + gc];
      }
      y[ybase + gr * p.y_stride + gc] = v;
    }
  }
}

// The wide variant for layers of 128 or more outputs: a 128 x 128 workgroup tile, each
// invocation accumulating an 8 x 8 block (twice the arithmetic per workgroup-memory load).
const WM: u32 = 128u;
const WN: u32 = 128u;
const WK: u32 = 16u;

var<workgroup> wa_tile: array<f32, 2048>; // [WK][WM]
var<workgroup> wb_tile: array<f32, 2048>; // [WK][WN]

@compute @workgroup_size(16, 16, 1)
fn dense_wide(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let z = wid.z;
  let row0 = wid.y * WM;
  let col0 = wid.x * WN;
  let tid = lid.y * 16u + lid.x;
  let xbase = z * p.x_member;
  let wbase = p.w_off + z * p.w_member;
  let nbase = z * p.in_member;
  var acc: array<f32, 64>;
  for (var i = 0u; i < 64u; i++) { acc[i] = 0.0; }

  for (var kt = 0u; kt < p.k; kt += WK) {
    for (var i = 0u; i < 8u; i++) {
      let e = tid + i * 256u;
      let r = e / WK;
      let kk = e % WK;
      let gr = row0 + r;
      let gk = kt + kk;
      var v = 0.0;
      if (gr < p.m && gk < p.k) {
        v = x[xbase + gr * p.x_stride + gk];
        if ((p.flags & FLAG_IN_NORM) != 0u) {
          v = (v - wts[p.in_shift_off + nbase + gk]) * wts[p.in_scale_off + nbase + gk];
          if ((p.flags & FLAG_CLIP) != 0u) { v = clamp(v, -p.clip, p.clip); }
        }
      }
      wa_tile[kk * WM + r] = v;
    }
    for (var i = 0u; i < 8u; i++) {
      let e = tid + i * 256u;
      let kk = e / WN;
      let c = e % WN;
      let gk = kt + kk;
      let gc = col0 + c;
      var v = 0.0;
      if (gk < p.k && gc < p.n) { v = wts[wbase + gk * p.n + gc]; }
      wb_tile[kk * WN + c] = v;
    }
    workgroupBarrier();
    for (var kk = 0u; kk < WK; kk++) {
      var a: array<f32, 8>;
      var b: array<f32, 8>;
      let ar = kk * WM + lid.y * 8u;
      let br = kk * WN + lid.x;
      for (var i = 0u; i < 8u; i++) {
        a[i] = wa_tile[ar + i];
        b[i] = wb_tile[br + i * 16u];
      }
      for (var i = 0u; i < 8u; i++) {
        for (var j = 0u; j < 8u; j++) {
          acc[i * 8u + j] = fma(a[i], b[j], acc[i * 8u + j]);
        }
      }
    }
    workgroupBarrier();
  }

  let ybase = p.y_off + z * p.y_member;
  let bbase = p.b_off + z * p.b_member;
  let obase = z * p.out_member;
  for (var i = 0u; i < 8u; i++) {
    let gr = row0 + lid.y * 8u + i;
    if (gr >= p.m) { continue; }
    for (var j = 0u; j < 8u; j++) {
      let gc = col0 + lid.x + j * 16u;
      if (gc >= p.n) { continue; }
      var v = activate(acc[i * 8u + j] + wts[bbase + gc], p.act);
      if ((p.flags & FLAG_OUT_AFFINE) != 0u) {
        v = v * wts[p.out_scale_off + obase + gc] + wts[p.out_shift_off + obase + gc];
      }
      y[ybase + gr * p.y_stride + gc] = v;
    }
  }
}

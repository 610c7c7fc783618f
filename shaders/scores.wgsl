// Uncertainty scores. Epistemic (and Mahalanobis for small batches on hardware): a workgroup
// holds ROWS environments, one lane per active dim (up to 64), so that no invocation walks a row
// alone: a row's work is spread over its lanes and summed in workgroup memory. Mahalanobis for
// large batches: one invocation per environment (below).
//   mahalanobis: alea = || W (o_A - mu) || with the whitening matrix W = L^-1 (f64 on the host,
//                stored transposed: lane r reads column r, so that a warp's reads are adjacent).
//   epistemic:   fbar = mean over members of the predicted Delta o_A;
//                epis = sqrt( sum_j mult_j (fbar_j - (o_t - o_{t-1})_{A_j})^2 / |G| ),
//                mult_j being how many times active dim j appears in G.
// Index lists (A) and multiplicities are stored in the weight buffer as exact small floats.
// Both kernels step through the batch in strides of the dispatched workgroups, so that any
// batch fits in one dispatch.

// struct Misc: see common.wgsl

const LANES: u32 = 64u;
const ROWS: u32 = 4u;

@group(0) @binding(0) var<uniform> m: Misc;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> alea: array<f32>;
@group(0) @binding(4) var<storage, read> ens_out: array<f32>;
@group(0) @binding(5) var<storage, read> ens_in: array<f32>;
@group(0) @binding(6) var<storage, read_write> epis: array<f32>;
@group(0) @binding(7) var<storage, read_write> pred: array<f32>;

var<workgroup> red: array<f32, 256>; // [ROWS][LANES]: the values being summed

// The sum of every lane's `v` in row `y` of the workgroup (a tree in workgroup memory; every
// invocation of the workgroup must call it).
fn row_sum(y: u32, j: u32, v: f32) -> f32 {
  red[y * LANES + j] = v;
  workgroupBarrier();
  for (var s = LANES / 2u; s > 0u; s >>= 1u) {
    if (j < s) {
      red[y * LANES + j] += red[y * LANES + j + s];
    }
    workgroupBarrier();
  }
  let total = red[y * LANES];
  workgroupBarrier();
  return total;
}

// Mahalanobis: one invocation per environment, MROWS to a workgroup. Its centred observation
// goes into its own column of `dcol` (workgroup memory used as an array each invocation indexes
// at run time; no other invocation reads it, so there is no barrier); W is read from a uniform
// buffer at the same address by every invocation (the constant cache's broadcast), four rows
// of one column a vec4: `wq[c * 16 + q]` holds W[4q + j][c] for j = 0..3, zero above the diagonal
// and past the last row (the host packs it). Four rows of W d at a time, W's upper triangle
// skipped.
const MROWS: u32 = 64u;
var<workgroup> dcol: array<f32, 4096>; // [MAX_ACTIVE_DIMS][MROWS]
@group(0) @binding(8) var<uniform> wq: array<vec4<f32>, 1024>; // [MAX_ACTIVE_DIMS][MAX_ACTIVE_DIMS / 4]

@compute @workgroup_size(64, 1, 1)
fn mahalanobis(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
  let t = lid.x;
  let a = m.a_dim;
  for (var g = wid.x; g * MROWS < m.n; g += nwg.x) {
    let i = g * MROWS + t;
    if (i >= m.n) {
      break;
    }
    for (var c = 0u; c < a; c++) {
      dcol[c * MROWS + t] = obs[i * m.obs_dim + u32(wts[m.active_off + c])] - wts[m.mean_off + c];
    }
    var total = 0.0;
    for (var r = 0u; r < a; r += 4u) {
      var z = vec4<f32>(0.0);
      let last = min(r + 3u, a - 1u);
      for (var c = 0u; c <= last; c++) {
        z = fma(wq[c * 16u + r / 4u], vec4<f32>(dcol[c * MROWS + t]), z);
      }
      total += dot(z, z);
    }
    alea[i] = sqrt(total);
  }
}

// The lane kernel for small batches: a workgroup holds ROWS environments, one lane per active
// dim, and sums each row's squares in workgroup memory (a hardware GPU runs it faster than the
// per-environment kernel above while the batch is small: it gives the card 64x the invocations).
var<workgroup> dz: array<f32, 256>; // [ROWS][LANES]: the centred observation

@compute @workgroup_size(64, 4, 1)
fn mahalanobis_lanes(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>) {
  let r = lid.x;
  let y = lid.y;
  for (var g = wid.x; g * ROWS < m.n; g += nwg.x) {
    let i = g * ROWS + y;
    let live = i < m.n && r < m.a_dim;
    var d = 0.0;
    if (live) {
      d = obs[i * m.obs_dim + u32(wts[m.active_off + r])] - wts[m.mean_off + r];
    }
    dz[y * LANES + r] = d;
    workgroupBarrier();
    var z = 0.0;
    if (live) {
      for (var c = 0u; c <= r; c++) {
        z = fma(wts[m.whiten_off + c * m.a_dim + r], dz[y * LANES + c], z);
      }
    }
    let total = row_sum(y, r, z * z);
    if (r == 0u && i < m.n) {
      alea[i] = sqrt(total);
    }
  }
}

@compute @workgroup_size(64, 4, 1)
fn epistemic(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
  let j = lid.x;
  let y = lid.y;
  let inv_k = 1.0 / f32(m.members);
  let in_stride = m.obs_dim + m.act_dim;
  for (var g = wid.x; g * ROWS < m.n; g += nwg.x) {
    let i = g * ROWS + y;
    var sq = 0.0;
    if (i < m.n && j < m.a_dim) {
      var f = 0.0;
      for (var k = 0u; k < m.members; k++) {
        f += ens_out[k * m.ens_stride + i * m.a_dim + j];
      }
      let p = f * inv_k;
      pred[i * m.a_dim + j] = p;
      let a = u32(wts[m.active_off + j]);
      let res = p - (obs[i * m.obs_dim + a] - ens_in[i * in_stride + a]);
      sq = wts[m.g_mult_off + j] * res * res;
    }
    let total = row_sum(y, j, sq);
    if (j == 0u && i < m.n) {
      epis[i] = sqrt(total / f32(m.g_count));
    }
  }
}

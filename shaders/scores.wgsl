// Uncertainty scores, one invocation per environment.
//   mahalanobis: alea = || L^-1 (o_A - mu) ||, by forward substitution with the Cholesky factor L.
//   epistemic:   fbar = mean over members of the predicted Delta o_A;
//                epis = sqrt( mean_{j in G} (fbar_j - (o_t - o_{t-1})_{A_j})^2 ).
// Index lists (A, G) are stored in the weight buffer as exact small floats.

// struct Misc: see common.wgsl

const MAX_A: u32 = 64u;

@group(0) @binding(0) var<uniform> m: Misc;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> alea: array<f32>;
@group(0) @binding(4) var<storage, read> ens_out: array<f32>;
@group(0) @binding(5) var<storage, read> ens_in: array<f32>;
@group(0) @binding(6) var<storage, read_write> epis: array<f32>;
@group(0) @binding(7) var<storage, read_write> pred: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn mahalanobis(@builtin(global_invocation_id) gid: vec3<u32>) {
  let i = gid.x;
  if (i >= m.n) { return; }
  var zv: array<f32, MAX_A>;
  var acc = 0.0;
  let row = i * m.obs_dim;
  for (var r = 0u; r < m.a_dim; r++) {
    let src = u32(wts[m.active_off + r]);
    var s = obs[row + src] - wts[m.mean_off + r];
    let lrow = m.chol_off + r * m.a_dim;
    for (var c = 0u; c < r; c++) {
      s = fma(-wts[lrow + c], zv[c], s);
    }
    let zr = s / wts[lrow + r];
    zv[r] = zr;
    acc = fma(zr, zr, acc);
  }
  alea[i] = sqrt(acc);
}

@compute @workgroup_size(64, 1, 1)
fn epistemic(@builtin(global_invocation_id) gid: vec3<u32>) {
  let i = gid.x;
  if (i >= m.n) { return; }
  let inv_k = 1.0 / f32(m.members);
  for (var j = 0u; j < m.a_dim; j++) {
    var f = 0.0;
    for (var k = 0u; k < m.members; k++) {
      f += ens_out[k * m.ens_stride + i * m.a_dim + j];
    }
    pred[i * m.a_dim + j] = f * inv_k;
  }
  let in_stride = m.obs_dim + m.act_dim;
  var s = 0.0;
  for (var g = 0u; g < m.g_count; g++) {
    let j = u32(wts[m.reliable_off + g]);
    let a = u32(wts[m.active_off + j]);
    let observed = obs[i * m.obs_dim + a] - ens_in[i * in_stride + a];
    let r = pred[i * m.a_dim + j] - observed;
    s = fma(r, r, s);
  }
  epis[i] = sqrt(s / f32(m.g_count));
}

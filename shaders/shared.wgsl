// The device transport's two ends of a step, on the buffers shared with the physics worker.
//   sense: o_raw = o + n_raw and (where the host gave recovery's offsets: a recovery gate,
//          global or of any row, can fire) o_rec = o + n_rec, from
//          the worker's rows [o (obs_dim), cube height] and the host's sensor offsets (raw's
//          n x obs_dim, then recovery's), so that the observation never reaches the host
//   emit:  the applied actions a' of the step's packed record, into the worker's action buffer

// struct Misc: see common.wgsl

@group(0) @binding(0) var<uniform> m: Misc;
@group(0) @binding(1) var<storage, read> phys: array<f32>;
@group(0) @binding(2) var<storage, read> noise: array<f32>;
@group(0) @binding(3) var<storage, read_write> obs_raw: array<f32>;
@group(0) @binding(4) var<storage, read_write> obs_rec: array<f32>;
@group(0) @binding(5) var<storage, read> out: array<f32>;
@group(0) @binding(6) var<storage, read_write> act_out: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn sense(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let total = m.n * m.obs_dim;
  for (var e = gid.x; e < total; e += nwg.x * 64u) {
    let o = phys[(e / m.obs_dim) * (m.obs_dim + 1u) + e % m.obs_dim];
    obs_raw[e] = o + noise[e];
    if (m.has_rec != 0u) {
      obs_rec[e] = o + noise[total + e];
    }
  }
}

@compute @workgroup_size(64, 1, 1)
fn emit(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let total = m.n * m.act_dim;
  for (var e = gid.x; e < total; e += nwg.x * 64u) {
    act_out[e] = out[(e / m.act_dim) * m.out_stride + 3u + e % m.act_dim];
  }
}

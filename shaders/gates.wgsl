// Gates, observation selection and dampening.
//   select:   R, D from the method's rules; o_used = R ? o_recovered : o_raw.
//   finalize: a' = D ? keep * a : a, packed with alea, epis and the flags into one record
//             per environment [alea, epis, flags, a'_0 .. a'_{act-1}] for a single readback;
//             and [o_used, a'] written as the next step's ensemble input, so that the host
//             need not upload what the device already holds.
// Rules: 0 never, 1 always, 2 alea > tau_alea, 3 epis > tau_epis, 4 either.
// Hold flags (gate hysteresis, decided on the host from the earlier steps): where m.has_hold,
// bit 1 keeps environment i's recovery gate on and bit 2 its dampening gate, whatever the rule;
// bit 4 keeps the recovery gate off and bit 8 the dampening gate (on wins where both are set).

// struct Misc: see common.wgsl

@group(0) @binding(0) var<uniform> m: Misc;
@group(0) @binding(1) var<storage, read> alea: array<f32>;
@group(0) @binding(2) var<storage, read> epis: array<f32>;
@group(0) @binding(3) var<storage, read> obs_raw: array<f32>;
@group(0) @binding(4) var<storage, read> obs_rec: array<f32>;
@group(0) @binding(5) var<storage, read_write> used: array<f32>;
@group(0) @binding(6) var<storage, read_write> flags: array<u32>;
@group(0) @binding(7) var<storage, read> flags_in: array<u32>;
@group(0) @binding(8) var<storage, read> act: array<f32>;
@group(0) @binding(9) var<storage, read_write> out: array<f32>;
@group(0) @binding(10) var<storage, read_write> ens_next: array<f32>;
@group(0) @binding(11) var<storage, read> hold: array<u32>;

fn fires(rule: u32, a: f32, e: f32) -> bool {
  let ea = m.has_prev != 0u && e > m.tau_epis;
  switch rule {
    case 1u: { return true; }
    case 2u: { return a > m.tau_alea; }
    case 3u: { return ea; }
    case 4u: { return a > m.tau_alea || ea; }
    default: { return false; }
  }
}

// Both kernels take one invocation per element (not per environment) and step through the
// batch in strides of the whole dispatch, so that any batch fits in one dispatch.
@compute @workgroup_size(64, 1, 1)
fn select_obs(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let total = m.n * m.obs_dim;
  for (var e = gid.x; e < total; e += nwg.x * 64u) {
    let i = e / m.obs_dim;
    let a = alea[i];
    let ep = epis[i];
    let h = select(0u, hold[i], m.has_hold != 0u);
    let r = (fires(m.recover_rule, a, ep) && (h & 4u) == 0u) || (h & 1u) != 0u;
    if (e % m.obs_dim == 0u) {
      let d = (fires(m.dampen_rule, a, ep) && (h & 8u) == 0u) || (h & 2u) != 0u;
      flags[i] = select(0u, 1u, r) | select(0u, 2u, d);
    }
    used[e] = select(obs_raw[e], obs_rec[e], r);
  }
}

@compute @workgroup_size(64, 1, 1)
fn finalize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let width = m.obs_dim + m.act_dim;
  let total = m.n * width;
  for (var e = gid.x; e < total; e += nwg.x * 64u) {
    let i = e / width;
    let j = e % width;
    let o = i * m.out_stride;
    if (j < m.obs_dim) {
      ens_next[e] = used[i * m.obs_dim + j];
    } else {
      let f = flags_in[i];
      let a = act[i * m.act_dim + j - m.obs_dim] * select(1.0, m.keep, (f & 2u) != 0u);
      out[o + 3u + j - m.obs_dim] = a;
      ens_next[e] = a;
    }
    if (j == 0u) {
      out[o] = alea[i];
      out[o + 1u] = select(bitcast<f32>(0x7fc00000u), epis[i], m.has_prev != 0u);
      out[o + 2u] = f32(flags_in[i]);
    }
  }
}

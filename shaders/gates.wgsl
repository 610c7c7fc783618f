// Gates, observation selection and dampening.
//   select:   R, D from the method's rules; o_used = R ? o_recovered : o_raw.
//   finalize: a' = D ? keep * a : a, packed with alea, epis and the flags into one record
//             per environment [alea, epis, flags, a'_0 .. a'_{act-1}] for a single readback;
//             and [o_used, a'] written as the next step's ensemble input, so that the host
//             need not upload what the device already holds.
// Rules: 0 never, 1 always, 2 alea > tau_alea, 3 epis > tau_epis, 4 either.
// Per-row gates (where m.has_rows; else m's for every row): environment i's recovery rule in
// bits 0-3 of rows[i].rules, its dampening rule in bits 4-7, its keep factor and thresholds;
// and its hold flags in bits 8-15 (gate hysteresis, decided on the host from the earlier
// steps): 1 keeps the recovery gate on and 2 the dampening gate, whatever the rule; 4 keeps the
// recovery gate off and 8 the dampening gate (on wins where both are set).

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
@group(0) @binding(11) var<storage, read> rows: array<RowGates>;

struct RowGates {
  rules: u32, keep: f32, tau_alea: f32, tau_epis: f32,
}

fn row_gates(i: u32) -> RowGates {
  if (m.has_rows != 0u) {
    return rows[i];
  }
  return RowGates(m.recover_rule | (m.dampen_rule << 4u), m.keep, m.tau_alea, m.tau_epis);
}

fn fires(rule: u32, a: f32, e: f32, g: RowGates) -> bool {
  let ea = m.has_prev != 0u && e > g.tau_epis;
  switch rule {
    case 1u: { return true; }
    case 2u: { return a > g.tau_alea; }
    case 3u: { return ea; }
    case 4u: { return a > g.tau_alea || ea; }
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
    let g = row_gates(i);
    let h = g.rules >> 8u;
    let r = (fires(g.rules & 15u, a, ep, g) && (h & 4u) == 0u) || (h & 1u) != 0u;
    if (e % m.obs_dim == 0u) {
      let d = (fires((g.rules >> 4u) & 15u, a, ep, g) && (h & 8u) == 0u) || (h & 2u) != 0u;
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
      let a = act[i * m.act_dim + j - m.obs_dim] * select(1.0, row_gates(i).keep, (f & 2u) != 0u);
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

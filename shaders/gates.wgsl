// Gates, observation selection and dampening, one invocation per environment.
//   select:   R, D from the method's rules; o_used = R ? o_recovered : o_raw.
//   finalize: a' = D ? keep * a : a, packed with alea, epis and the flags into one record
//             per environment [alea, epis, flags, a'_0 .. a'_{act-1}] for a single readback;
//             and [o_used, a'] written as the next step's ensemble input, so that the host
//             need not upload what the device already holds.
// Rules: 0 never, 1 always, 2 alea > tau_alea, 3 epis > tau_epis, 4 either.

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

@compute @workgroup_size(64, 1, 1)
fn select_obs(@builtin(global_invocation_id) gid: vec3<u32>) {
  let i = gid.x;
  if (i >= m.n) { return; }
  let a = alea[i];
  let e = epis[i];
  let r = fires(m.recover_rule, a, e);
  let d = fires(m.dampen_rule, a, e);
  flags[i] = select(0u, 1u, r) | select(0u, 2u, d);
  let base = i * m.obs_dim;
  for (var j = 0u; j < m.obs_dim; j++) {
    used[base + j] = select(obs_raw[base + j], obs_rec[base + j], r);
  }
}

@compute @workgroup_size(64, 1, 1)
fn finalize(@builtin(global_invocation_id) gid: vec3<u32>) {
  let i = gid.x;
  if (i >= m.n) { return; }
  let f = flags_in[i];
  let o = i * m.out_stride;
  out[o] = alea[i];
  out[o + 1u] = select(bitcast<f32>(0x7fc00000u), epis[i], m.has_prev != 0u);
  out[o + 2u] = f32(f);
  let factor = select(1.0, m.keep, (f & 2u) != 0u);
  let e = i * (m.obs_dim + m.act_dim);
  for (var j = 0u; j < m.act_dim; j++) {
    let a = act[i * m.act_dim + j] * factor;
    out[o + 3u + j] = a;
    ens_next[e + m.obs_dim + j] = a;
  }
  for (var j = 0u; j < m.obs_dim; j++) {
    ens_next[e + j] = used[i * m.obs_dim + j];
  }
}

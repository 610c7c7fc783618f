// Shared by scores.wgsl and gates.wgsl (prepended by the host): the per-step parameters.

struct Misc {
  n: u32, obs_dim: u32, a_dim: u32, act_dim: u32,
  members: u32, g_count: u32, active_off: u32, mean_off: u32,
  whiten_off: u32, g_mult_off: u32, ens_stride: u32, has_prev: u32,
  recover_rule: u32, dampen_rule: u32, tau_alea: f32, tau_epis: f32,
  keep: f32, out_stride: u32, has_rows: u32, has_rec: u32,
}

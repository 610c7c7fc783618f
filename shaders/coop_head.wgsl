// The ensemble head (head.wgsl's `ensemble_head`: the mean prediction as one linear map of the
// members' last hidden layers side by side, then the epistemic score) on tensor cores at
// float32-level accuracy (coop_split.wgsl: the f16 pairs); after common.wgsl, head.wgsl (its
// bindings, `hidden` and `finish`) and coop_split.wgsl, for batches from the host's
// `--tensor-split-rows-from` rows, where the members' hidden width is a multiple of 16 and the
// outputs at most 48.
//
// A workgroup: 256 invocations, 8 subgroups of 32, 128 rows at a time (striding through the
// batch); the K * kin inputs in steps of 16 (one member's each), staged as f16 pairs in workgroup
// memory with the next step's reads in registers meanwhile. Subgroup s takes rows 16 s .. +15 and
// the 48 output columns as 3 blocks of 16 x 16, one accumulator each.

const CH_ROWS: u32 = 128u;
// f16 between the B tile's rows (48 columns, padded against bank conflicts)
const CBH_STRIDE: u32 = 56u;

// each invocation's share of its row's weighted squared residuals (two invocations a row)
var<workgroup> ch_sq: array<f32, 256>;

// An invocation's reads of one k-step: hidden rows t / 4 and t / 4 + 64 of row group g at input
// quad t % 4 (clamped into the batch as `hidden` does), and for t < 192 the folded weights' row
// t / 12 at column quad t % 12 (zero past the outputs).
struct CoopHeadReads { a0: vec4<f32>, a1: vec4<f32>, b: vec4<f32> }

fn coop_head_reads(g: u32, kt: u32, t: u32) -> CoopHeadReads {
  let z = kt / hp.kin;
  let off = z * hp.x_member4 + (kt - z * hp.kin) / 4u + t % 4u;
  let r = g * CH_ROWS + t / 4u;
  let bq = t % 12u;
  var b = vec4<f32>(0.0);
  if (t < 192u && bq < hp.quads) {
    b = wts4[hp.w_off4 + (kt + t / 12u) * hp.quads + bq];
  }
  return CoopHeadReads(hidden(r, off), hidden(r + 64u, off), b);
}

fn coop_head_store(t: u32, v: CoopHeadReads) {
  split_a_rows(t, v.a0, v.a1);
  if (t < 192u) {
    split_b((t / 12u) * CBH_STRIDE + (t % 12u) * 4u, v.b, hp.coop_scale);
  }
}

// One block of the mean prediction (columns c0 .. c0 + 15) out through subgroup s's scratch:
// lane l finishes row i (its row l / 2 of the subgroup's) at columns 8 (l % 2) .. +7 (`finish`:
// c added, pred written) and returns their weighted squared residuals. Every invocation of the
// workgroup calls it (its barriers).
fn coop_head_block(c: coop_mat16x16<f32, C>, s: u32, lane: u32, i: u32, c0: u32) -> f32 {
  let e = coop_to_lanes(c, s, lane);
  let j = c0 + (lane % 2u) * 8u;
  let back = 1.0 / hp.coop_scale;
  var total = 0.0;
  for (var u = 0u; u < 8u; u++) {
    total += finish(i, j + u, cscratch[e + u] * back);
  }
  workgroupBarrier();
  return total;
}

@compute @workgroup_size(256, 1, 1)
fn ensemble_head_coop(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>) {
  let s = t / 32u;
  let lane = t % 32u;
  let a_off = s * 16u * CA_STRIDE;
  let k_all = hp.members * hp.kin;
  for (var g = wid.x; g * CH_ROWS < m.n; g += nwg.x) {
    var c0 = coop_mat16x16<f32, C>();
    var c1 = coop_mat16x16<f32, C>();
    var c2 = coop_mat16x16<f32, C>();
    var v = coop_head_reads(g, 0u, t);
    for (var kt = 0u; kt < k_all; kt += 16u) {
      coop_head_store(t, v);
      workgroupBarrier();
      if (kt + 16u < k_all) {
        v = coop_head_reads(g, kt + 16u, t);
      }
      let ah = coop_a_hi(a_off);
      let al = coop_a_lo(a_off);
      c0 = mma3(ah, al, coop_b_hi(0u, CBH_STRIDE), coop_b_lo(0u, CBH_STRIDE), c0);
      c1 = mma3(ah, al, coop_b_hi(16u, CBH_STRIDE), coop_b_lo(16u, CBH_STRIDE), c1);
      c2 = mma3(ah, al, coop_b_hi(32u, CBH_STRIDE), coop_b_lo(32u, CBH_STRIDE), c2);
      workgroupBarrier();
    }
    let i = g * CH_ROWS + s * 16u + lane / 2u;
    ch_sq[t] = coop_head_block(c0, s, lane, i, 0u) + coop_head_block(c1, s, lane, i, 16u) + coop_head_block(c2, s, lane, i, 32u);
    workgroupBarrier();
    if (lane % 2u == 0u && i < m.n) {
      epis[i] = sqrt((ch_sq[t] + ch_sq[t + 1u]) / f32(m.g_count));
    }
    workgroupBarrier();
  }
}

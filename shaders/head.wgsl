// The ensemble's head in one dispatch: the last layer of every member, the mean over members
// and the epistemic score. With an identity last activation the mean prediction is one linear
// map of the members' last hidden layers side by side (the host folds each member's output
// scale and the 1/K into the stacked weights H, in f64):
//   pred = [h_1 .. h_K] H + c,   c = mean over members of (b_z * s_z + t_z)
//   epis = sqrt( sum_j mult_j (pred_j - (o_t - o_{t-1})_{A_j})^2 / |G| )
// A workgroup takes HEAD_ROWS rows. Its invocations form `slots` = 4 row groups x `quads`
// column quads, repeated `slices` times: each slice takes its share of the K * kin inputs, and
// each invocation accumulates 4 rows x 4 columns over it, reading vec4s of the hidden layer and
// of H straight from memory. The slices' partial sums meet in workgroup memory.

// struct Misc: see common.wgsl

struct Head {
  kin: u32, members: u32, quads: u32, slices: u32,
  x_stride4: u32, x_member4: u32, w_off4: u32, b_off: u32,
  // the outputs (columns of the folded weights: all of A for the prediction, G's for the score
  // alone) and where column c's index into A lies (as a float)
  _pad1: u32, cols: u32, cols_off: u32, _pad0: u32,
}

@group(0) @binding(0) var<uniform> m: Misc;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> wts4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> h4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> obs: array<f32>;
@group(0) @binding(5) var<storage, read> ens_in: array<f32>;
@group(0) @binding(6) var<storage, read_write> epis: array<f32>;
@group(0) @binding(7) var<storage, read_write> pred: array<f32>;
@group(0) @binding(8) var<uniform> hp: Head;

const HEAD_ROWS: u32 = 16u;
// row stride of `sq`: at most 16 column quads (64 outputs)
const HEAD_QUADS: u32 = 16u;

// [slice][row][quad]: slices * HEAD_ROWS * quads <= (256 / (4 quads)) * 16 * quads = 1024
var<workgroup> part: array<vec4<f32>, 1024>;
// [row][column quad]: the weighted squared residuals of a quad's four outputs, summed
var<workgroup> sq: array<f32, 256>;

// Row r's vec4 at `off` (vec4s into a member's hidden layer), the row clamped into the batch
// (rows past it are read but never written).
fn hidden(r: u32, off: u32) -> vec4<f32> {
  return h4[min(r, m.n - 1u) * hp.x_stride4 + off];
}

// One output, column c of the folded weights: the partial sums' total plus c's bias; pred
// written (at c's index j into A), the weighted squared residual returned (zero outside the
// batch or the outputs).
fn finish(i: u32, c: u32, v: f32) -> f32 {
  if (i >= m.n || c >= hp.cols) { return 0.0; }
  let p = v + wts[hp.b_off + c];
  let j = u32(wts[hp.cols_off + c]);
  pred[i * m.a_dim + j] = p;
  let a = u32(wts[m.active_off + j]);
  let res = p - (obs[i * m.obs_dim + a] - ens_in[i * (m.obs_dim + m.act_dim) + a]);
  return wts[m.g_mult_off + j] * res * res;
}

@compute @workgroup_size(256, 1, 1)
fn ensemble_head(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
  let q = hp.quads;
  let slots = 4u * q;
  let s = t / slots;
  let cq = t % slots % q;
  let rg = t % slots / q;
  // this slice's inputs, in vec4s of the K * kin
  let kq_all = hp.members * hp.kin / 4u;
  let kq0 = s * kq_all / hp.slices;
  let kq1 = (s + 1u) * kq_all / hp.slices;
  let kin4 = hp.kin / 4u;
  for (var g = wid.x; g * HEAD_ROWS < m.n; g += nwg.x) {
    let r0 = g * HEAD_ROWS + rg * 4u;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    if (s < hp.slices) {
      // member z, its vec4 c of the hidden layer
      var z = kq0 / kin4;
      var c = kq0 - z * kin4;
      var off = z * hp.x_member4 + c;
      var w = hp.w_off4 + kq0 * 4u * q + cq;
      for (var kq = kq0; kq < kq1; kq++) {
        let h0 = hidden(r0, off);
        let h1 = hidden(r0 + 1u, off);
        let h2 = hidden(r0 + 2u, off);
        let h3 = hidden(r0 + 3u, off);
        let w0 = wts4[w];
        let w1 = wts4[w + q];
        let w2 = wts4[w + 2u * q];
        let w3 = wts4[w + 3u * q];
        a0 = fma(vec4<f32>(h0.x), w0, a0); a0 = fma(vec4<f32>(h0.y), w1, a0); a0 = fma(vec4<f32>(h0.z), w2, a0); a0 = fma(vec4<f32>(h0.w), w3, a0);
        a1 = fma(vec4<f32>(h1.x), w0, a1); a1 = fma(vec4<f32>(h1.y), w1, a1); a1 = fma(vec4<f32>(h1.z), w2, a1); a1 = fma(vec4<f32>(h1.w), w3, a1);
        a2 = fma(vec4<f32>(h2.x), w0, a2); a2 = fma(vec4<f32>(h2.y), w1, a2); a2 = fma(vec4<f32>(h2.z), w2, a2); a2 = fma(vec4<f32>(h2.w), w3, a2);
        a3 = fma(vec4<f32>(h3.x), w0, a3); a3 = fma(vec4<f32>(h3.y), w1, a3); a3 = fma(vec4<f32>(h3.z), w2, a3); a3 = fma(vec4<f32>(h3.w), w3, a3);
        w += 4u * q;
        c++;
        off++;
        if (c == kin4) {
          c = 0u;
          off += hp.x_member4 - kin4;
        }
      }
    }
    if (s < hp.slices) {
      let pb = (s * HEAD_ROWS + rg * 4u) * q + cq;
      part[pb] = a0;
      part[pb + q] = a1;
      part[pb + 2u * q] = a2;
      part[pb + 3u * q] = a3;
    }
    workgroupBarrier();
    // one invocation per row and column quad: the slices' total, then the outputs
    if (t < HEAD_ROWS * q) {
      let row = t / q;
      let oq = t % q;
      var v = vec4<f32>(0.0);
      for (var s2 = 0u; s2 < hp.slices; s2++) {
        v += part[(s2 * HEAD_ROWS + row) * q + oq];
      }
      sq[row * HEAD_QUADS + oq] = finish_quad(g * HEAD_ROWS + row, oq, v);
    }
    workgroupBarrier();
    write_epis(g, t, q);
    workgroupBarrier();
  }
}

// Row i's output quad oq from its sum v (c not yet added): `finish` of its four outputs, summed.
fn finish_quad(i: u32, oq: u32, v: vec4<f32>) -> f32 {
  let j = oq * 4u;
  return finish(i, j, v.x) + finish(i, j + 1u, v.y) + finish(i, j + 2u, v.z) + finish(i, j + 3u, v.w);
}

// Invocation t < HEAD_ROWS: the epistemic score of row t of row group g, from the `q` quads'
// weighted squared residuals in `sq`.
fn write_epis(g: u32, t: u32, q: u32) {
  if (t < HEAD_ROWS) {
    let i = g * HEAD_ROWS + t;
    if (i < m.n) {
      var total = 0.0;
      for (var c = 0u; c < q; c++) {
        total += sq[t * HEAD_QUADS + c];
      }
      epis[i] = sqrt(total / f32(m.g_count));
    }
  }
}

// The head with the weights broadcast (`ensemble_head_bcast`), for large batches: the same map
// as `ensemble_head`. A workgroup takes HB_ROWS rows and 128 invocations, 4 groups of 32 (one
// subgroup each on 32-wide hardware) for 9 output columns each, so at most 36 outputs. Invocation
// l of group cg accumulates rows l, l + 32, l + 64, l + 96 for its 9 columns over every input.
// Each k-step stages HB_K inputs of the rows (row by row, rows padded by one vec4 against bank
// conflicts) and of H (per input quad and column, a vec4 over the quad's 4 inputs) in workgroup
// memory, the next k-step's read into registers during the products. All invocations of a group
// read the same weights at once (one broadcast read), and a row's 4 inputs with one vec4 read:
// 13 reads of workgroup memory per 144 products.
const HB_ROWS: u32 = 128u;
const HB_K: u32 = 32u;
// vec4s per row of the staged hidden tile (HB_K / 4, padded by one)
const HB_ROW: u32 = 9u;
// where H starts in `hb` (after HB_ROWS * HB_ROW vec4s); it holds HB_K / 4 x 36 vec4s
const HB_W: u32 = 1152u;
var<workgroup> hb: array<vec4<f32>, 1440>;
var<workgroup> hb_sq: array<f32, 512>;

// An invocation's share of one k-step's staging: the 8 input quads of row t of the tile, and
// three of the 288 (HB_K inputs x 9 quads) vec4s of H (the last one only for t < 32).
struct BcastReads {
  a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>,
  a4: vec4<f32>, a5: vec4<f32>, a6: vec4<f32>, a7: vec4<f32>,
  w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>,
}

// Input quad kq (of the K * kin) of row r, zero past the inputs.
fn bcast_hidden(r: u32, kq: u32) -> vec4<f32> {
  let kin4 = hp.kin / 4u;
  if (kq >= hp.members * kin4) { return vec4<f32>(0.0); }
  let z = kq / kin4;
  return hidden(r, z * hp.x_member4 + kq - z * kin4);
}

// Slot e (input kt + e / 9, column quad e % 9) of the k-step's H, zero past the inputs or the quads.
fn bcast_weight(kt: u32, e: u32) -> vec4<f32> {
  let k = kt + e / 9u;
  let qd = e % 9u;
  if (e >= HB_K * 9u || qd >= hp.quads || k >= hp.members * hp.kin) { return vec4<f32>(0.0); }
  return wts4[hp.w_off4 + k * hp.quads + qd];
}

fn bcast_reads(g: u32, kt: u32, t: u32) -> BcastReads {
  let r = g * HB_ROWS + t;
  let q0 = kt / 4u;
  return BcastReads(
    bcast_hidden(r, q0), bcast_hidden(r, q0 + 1u), bcast_hidden(r, q0 + 2u), bcast_hidden(r, q0 + 3u),
    bcast_hidden(r, q0 + 4u), bcast_hidden(r, q0 + 5u), bcast_hidden(r, q0 + 6u), bcast_hidden(r, q0 + 7u),
    bcast_weight(kt, t), bcast_weight(kt, t + 128u), bcast_weight(kt, t + 256u));
}

// Slot e's vec4 of H (four columns of one input) into the per-column layout.
fn bcast_store_w(e: u32, v: vec4<f32>) {
  if (e >= HB_K * 9u) { return; }
  let kl = e / 9u;
  let c = (e % 9u) * 4u;
  let b = HB_W + (kl / 4u) * 36u + c;
  let i = kl % 4u;
  hb[b][i] = v.x;
  hb[b + 1u][i] = v.y;
  hb[b + 2u][i] = v.z;
  hb[b + 3u][i] = v.w;
}

fn bcast_store(t: u32, v: BcastReads) {
  let b = t * HB_ROW;
  hb[b] = v.a0; hb[b + 1u] = v.a1; hb[b + 2u] = v.a2; hb[b + 3u] = v.a3;
  hb[b + 4u] = v.a4; hb[b + 5u] = v.a5; hb[b + 6u] = v.a6; hb[b + 7u] = v.a7;
  bcast_store_w(t, v.w0);
  bcast_store_w(t + 128u, v.w1);
  bcast_store_w(t + 256u, v.w2);
}

// An invocation's 4 rows x 9 columns: per column, a vec4 over the rows.
struct Cols9 {
  c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32>, c4: vec4<f32>,
  c5: vec4<f32>, c6: vec4<f32>, c7: vec4<f32>, c8: vec4<f32>,
}
// The 4 rows' values at the 4 inputs of a quad: k0 = each row's first input, and so on.
struct Quad4 { k0: vec4<f32>, k1: vec4<f32>, k2: vec4<f32>, k3: vec4<f32> }

// One column's 4 products of a quad: `a` plus the rows' inputs times the column's 4 weights.
fn bcast_col(a: vec4<f32>, h: Quad4, w: vec4<f32>) -> vec4<f32> {
  return fma(h.k3, vec4<f32>(w.w), fma(h.k2, vec4<f32>(w.z), fma(h.k1, vec4<f32>(w.y), fma(h.k0, vec4<f32>(w.x), a))));
}

// Input quad kq of the staged k-step, for rows l + 32 i and the 9 columns from staged column c0.
fn bcast_k(acc: ptr<function, Cols9>, l: u32, kq: u32, c0: u32) {
  let r0 = hb[l * HB_ROW + kq];
  let r1 = hb[(l + 32u) * HB_ROW + kq];
  let r2 = hb[(l + 64u) * HB_ROW + kq];
  let r3 = hb[(l + 96u) * HB_ROW + kq];
  let h = Quad4(vec4<f32>(r0.x, r1.x, r2.x, r3.x), vec4<f32>(r0.y, r1.y, r2.y, r3.y),
                vec4<f32>(r0.z, r1.z, r2.z, r3.z), vec4<f32>(r0.w, r1.w, r2.w, r3.w));
  let w = HB_W + kq * 36u + c0;
  (*acc).c0 = bcast_col((*acc).c0, h, hb[w]);
  (*acc).c1 = bcast_col((*acc).c1, h, hb[w + 1u]);
  (*acc).c2 = bcast_col((*acc).c2, h, hb[w + 2u]);
  (*acc).c3 = bcast_col((*acc).c3, h, hb[w + 3u]);
  (*acc).c4 = bcast_col((*acc).c4, h, hb[w + 4u]);
  (*acc).c5 = bcast_col((*acc).c5, h, hb[w + 5u]);
  (*acc).c6 = bcast_col((*acc).c6, h, hb[w + 6u]);
  (*acc).c7 = bcast_col((*acc).c7, h, hb[w + 7u]);
  (*acc).c8 = bcast_col((*acc).c8, h, hb[w + 8u]);
}

// Row i (the invocation's i-th, 0..3) of its 9 columns: `finish` of each, summed.
fn bcast_finish(row: u32, i: u32, c0: u32, acc: Cols9) -> f32 {
  return finish(row, c0, acc.c0[i]) + finish(row, c0 + 1u, acc.c1[i]) + finish(row, c0 + 2u, acc.c2[i])
    + finish(row, c0 + 3u, acc.c3[i]) + finish(row, c0 + 4u, acc.c4[i]) + finish(row, c0 + 5u, acc.c5[i])
    + finish(row, c0 + 6u, acc.c6[i]) + finish(row, c0 + 7u, acc.c7[i]) + finish(row, c0 + 8u, acc.c8[i]);
}

@compute @workgroup_size(128, 1, 1)
fn ensemble_head_bcast(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
                       @builtin(num_workgroups) nwg: vec3<u32>) {
  let l = t % 32u;
  let c0 = (t / 32u) * 9u;
  let k_all = hp.members * hp.kin;
  for (var g = wid.x; g * HB_ROWS < m.n; g += nwg.x) {
    var acc: Cols9;
    var v = bcast_reads(g, 0u, t);
    for (var kt = 0u; kt < k_all; kt += HB_K) {
      bcast_store(t, v);
      workgroupBarrier();
      if (kt + HB_K < k_all) {
        v = bcast_reads(g, kt + HB_K, t);
      }
      bcast_k(&acc, l, 0u, c0); bcast_k(&acc, l, 1u, c0); bcast_k(&acc, l, 2u, c0); bcast_k(&acc, l, 3u, c0);
      bcast_k(&acc, l, 4u, c0); bcast_k(&acc, l, 5u, c0); bcast_k(&acc, l, 6u, c0); bcast_k(&acc, l, 7u, c0);
      workgroupBarrier();
    }
    let r0 = g * HB_ROWS + l;
    let grp = (t / 32u) * HB_ROWS + l;
    hb_sq[grp] = bcast_finish(r0, 0u, c0, acc);
    hb_sq[grp + 32u] = bcast_finish(r0 + 32u, 1u, c0, acc);
    hb_sq[grp + 64u] = bcast_finish(r0 + 64u, 2u, c0, acc);
    hb_sq[grp + 96u] = bcast_finish(r0 + 96u, 3u, c0, acc);
    workgroupBarrier();
    let i = g * HB_ROWS + t;
    if (i < m.n) {
      epis[i] = sqrt((hb_sq[t] + hb_sq[t + 128u] + hb_sq[t + 256u] + hb_sq[t + 384u]) / f32(m.g_count));
    }
    workgroupBarrier();
  }
}

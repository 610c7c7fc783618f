// Float32-level products on cooperative matrices (tensor cores), shared by coop.wgsl (dense
// layers) and coop_head.wgsl (the ensemble head): every f32 operand is split into two f16,
// x = hi + lo with hi = f16(x) and lo = f16(x - hi), and
//   a b ~ a_hi b_hi + a_hi b_lo + a_lo b_hi
// is taken on 16 x 16 x 16 matrices a k-step at a time and summed in f32 (`mma3`; the dropped
// a_lo b_lo is below 2^-22 |a b|).
// The weights are scaled by a power of two before their split (the host's `coop_scale`: their
// largest magnitude to about 2^14; exact), so that their lo parts stay out of f16's subnormal
// range, and the sums are scaled back before the epilogue. The activations are not scaled: f16
// holds magnitudes below 65504, and an input beyond it gives a non-finite output.
// The host prepends the `enable` lines (f16, wgpu_cooperative_matrix) and builds these kernels only
// where the adapter offers 16 x 16 x 16 cooperative matrices of f16 into f32 and subgroups of 32:
// their subgroups are the workgroup's invocations 32 s .. 32 s + 31.

// f16 between the A tile's rows (16 k, padded so that the 8 rows of a load fall in distinct banks)
const CA_STRIDE: u32 = 24u;

var<workgroup> ca_hi: array<f16, 3072>; // [128][CA_STRIDE]
var<workgroup> ca_lo: array<f16, 3072>;
var<workgroup> cb_hi: array<f16, 2176>; // [16][the kernel's B stride]
var<workgroup> cb_lo: array<f16, 2176>;
// one 16 x 16 block of f32 per subgroup, on its way to the epilogue
var<workgroup> cscratch: array<f32, 2048>;

// x = hi + lo for four values.
struct Halves4 { hi: vec4<f16>, lo: vec4<f16> }

fn halves4(v: vec4<f32>) -> Halves4 {
  let h = vec4<f16>(v);
  return Halves4(h, vec4<f16>(v - vec4<f32>(h)));
}

// Four consecutive inputs from element i of the A tile on, split; and four weights of the B tile,
// scaled, split.
fn split_a(i: u32, v: vec4<f32>) {
  let s = halves4(v);
  ca_hi[i] = s.hi.x; ca_hi[i + 1u] = s.hi.y; ca_hi[i + 2u] = s.hi.z; ca_hi[i + 3u] = s.hi.w;
  ca_lo[i] = s.lo.x; ca_lo[i + 1u] = s.lo.y; ca_lo[i + 2u] = s.lo.z; ca_lo[i + 3u] = s.lo.w;
}

fn split_b(i: u32, w: vec4<f32>, scale: f32) {
  let s = halves4(w * scale);
  cb_hi[i] = s.hi.x; cb_hi[i + 1u] = s.hi.y; cb_hi[i + 2u] = s.hi.z; cb_hi[i + 3u] = s.hi.w;
  cb_lo[i] = s.lo.x; cb_lo[i + 1u] = s.lo.y; cb_lo[i + 2u] = s.lo.z; cb_lo[i + 3u] = s.lo.w;
}

// Invocation t's two vec4s of a 128-row A tile (rows t / 4 and t / 4 + 64, k quad t % 4), split.
fn split_a_rows(t: u32, a0: vec4<f32>, a1: vec4<f32>) {
  let ak = (t % 4u) * 4u;
  split_a((t / 4u) * CA_STRIDE + ak, a0);
  split_a((t / 4u + 64u) * CA_STRIDE + ak, a1);
}

// The A tile's 16 x 16 block from element off (its first row's first k): hi or lo half.
fn coop_a_hi(off: u32) -> coop_mat16x16<f16, A> {
  return coopLoadT<coop_mat16x16<f16, A>>(&ca_hi[off], CA_STRIDE);
}

fn coop_a_lo(off: u32) -> coop_mat16x16<f16, A> {
  return coopLoadT<coop_mat16x16<f16, A>>(&ca_lo[off], CA_STRIDE);
}

// The B tile's 16 x 16 block from column c (rows `stride` f16 apart): hi or lo half.
fn coop_b_hi(c: u32, stride: u32) -> coop_mat16x16<f16, B> {
  return coopLoadT<coop_mat16x16<f16, B>>(&cb_hi[c], stride);
}

fn coop_b_lo(c: u32, stride: u32) -> coop_mat16x16<f16, B> {
  return coopLoadT<coop_mat16x16<f16, B>>(&cb_lo[c], stride);
}

// Accumulator c into subgroup s's scratch, for its lanes to read after the barrier: returns where
// lane l's eight values start (block row l / 2, columns 8 (l % 2) .. +7). Every invocation of the
// workgroup calls it; the caller ends its reads of the scratch with a barrier before the next call.
fn coop_to_lanes(c: coop_mat16x16<f32, C>, s: u32, lane: u32) -> u32 {
  coopStoreT(c, &cscratch[s * 256u], 16u);
  workgroupBarrier();
  return s * 256u + (lane / 2u) * 16u + (lane % 2u) * 8u;
}

// acc + a b over one k-step from the halves: a_hi b_hi + a_hi b_lo + a_lo b_hi. The k-step's
// products are summed from zero on the tensor cores and then added to acc as f32 matrices
// (rounded adds), not accumulated into acc there: with acc as the tensor cores' addend the
// parity test failed on an H100 and an H200 by about 2^-11 of the outputs (stop 40), as it would
// if their f32 accumulation kept fewer bits than f32 or truncated. On an H100 this still missed
// the tolerance (stop 41: 12x, from 29x).
fn mma3(ah: coop_mat16x16<f16, A>, al: coop_mat16x16<f16, A>, bh: coop_mat16x16<f16, B>, bl: coop_mat16x16<f16, B>,
        acc: coop_mat16x16<f32, C>) -> coop_mat16x16<f32, C> {
  let step = coopMultiplyAdd(al, bh, coopMultiplyAdd(ah, bl, coopMultiplyAdd(ah, bh, coop_mat16x16<f32, C>())));
  return acc + step;
}


// Dense layers on cooperative matrices (tensor cores) at float32-level accuracy: every f32
// operand is split into two f16, x = hi + lo with hi = f16(x) and lo = f16(x - hi), and
//   a b ~ a_hi b_hi + a_hi b_lo + a_lo b_hi
// is accumulated in f32 (the dropped a_lo b_lo is below 2^-22 |a b|). The weights are scaled by
// COOP_W_SCALE (a power of two: exact) before their split, so that the lo parts of weights down to
// 2^-11 stay out of f16's subnormal range, and the sums are scaled back before the epilogue. f16
// holds magnitudes below 65504: the host takes this kernel only for layers whose weights times
// COOP_W_SCALE fit (`--tensor-split`, gpu.rs), and an input beyond it gives a non-finite output.
//
// Built only where the adapter offers 16 x 16 x 16 cooperative matrices of f16 into f32 and
// subgroups of 32; the host prepends the `enable` lines, mlp.wgsl and dense.wgsl, whose input
// reads (`load_x4`, `load_w4`), output map (`epi4`) and stores (`store_quad_e`) this reuses.
//
// A workgroup: 256 invocations, 8 subgroups of 32; a 128 x 128 tile; k in steps of 16, staged as
// f16 pairs in workgroup memory with the next step's reads in registers meanwhile. Subgroup s takes
// tile rows 32 (s / 2) .. +31 and columns 64 (s % 2) .. +63: 2 x 4 blocks of 16 x 16, one
// accumulator each.

const CT_ROWS: u32 = 128u;
const CT_COLS: u32 = 128u;
// f16 between the A tile's rows (16 k, padded so that the 8 rows of a load fall in distinct banks)
const CA_STRIDE: u32 = 24u;
// f16 between the B tile's rows (128 columns, padded likewise)
const CB_STRIDE: u32 = 136u;
const COOP_W_SCALE: f32 = 256.0;

var<workgroup> ca_hi: array<f16, 3072>; // [128][CA_STRIDE]
var<workgroup> ca_lo: array<f16, 3072>;
var<workgroup> cb_hi: array<f16, 2176>; // [16][CB_STRIDE]
var<workgroup> cb_lo: array<f16, 2176>;
// one 16 x 16 block of f32 per subgroup, on its way to the epilogue
var<workgroup> cscratch: array<f32, 2048>;

// An invocation's reads of one k-step's tiles: A rows t / 4 and t / 4 + 64 at k quad t % 4, B rows
// t / 32 and t / 32 + 8 at column quad t % 32 (zero outside the matrices).
struct CoopReads { a0: vec4<f32>, a1: vec4<f32>, b0: vec4<f32>, b1: vec4<f32> }

fn coop_reads(o: Origin, kt: u32) -> CoopReads {
  let ar = o.tid / 4u;
  let ak = kt + (o.tid % 4u) * 4u;
  let bk = kt + o.tid / 32u;
  let bc = o.col0 + (o.tid % 32u) * 4u;
  return CoopReads(
    load_x4(o.row0 + ar, ak, o.xbase, o.nbase),
    load_x4(o.row0 + ar + 64u, ak, o.xbase, o.nbase),
    load_w4(bk, bc, o.wbase),
    load_w4(bk + 8u, bc, o.wbase));
}

// Four consecutive f32 from element i on, split into the hi and lo arrays.
fn split_a(i: u32, v: vec4<f32>) {
  let h = vec4<f16>(v);
  let l = vec4<f16>(v - vec4<f32>(h));
  ca_hi[i] = h.x; ca_hi[i + 1u] = h.y; ca_hi[i + 2u] = h.z; ca_hi[i + 3u] = h.w;
  ca_lo[i] = l.x; ca_lo[i + 1u] = l.y; ca_lo[i + 2u] = l.z; ca_lo[i + 3u] = l.w;
}

fn split_b(i: u32, w: vec4<f32>) {
  let v = w * COOP_W_SCALE;
  let h = vec4<f16>(v);
  let l = vec4<f16>(v - vec4<f32>(h));
  cb_hi[i] = h.x; cb_hi[i + 1u] = h.y; cb_hi[i + 2u] = h.z; cb_hi[i + 3u] = h.w;
  cb_lo[i] = l.x; cb_lo[i + 1u] = l.y; cb_lo[i + 2u] = l.z; cb_lo[i + 3u] = l.w;
}

fn coop_store_tiles(t: u32, q: CoopReads) {
  let ar = t / 4u;
  let ak = (t % 4u) * 4u;
  split_a(ar * CA_STRIDE + ak, q.a0);
  split_a((ar + 64u) * CA_STRIDE + ak, q.a1);
  let bk = t / 32u;
  let bc = (t % 32u) * 4u;
  split_b(bk * CB_STRIDE + bc, q.b0);
  split_b((bk + 8u) * CB_STRIDE + bc, q.b1);
}

// One accumulated block out: through the subgroup's scratch, scaled back, then the layer's output
// map and stores, lane l taking block row l / 2, columns 8 (l % 2) .. +7. Every invocation of the
// workgroup calls it (its barriers).
fn coop_out(c: coop_mat16x16<f32, C>, o: Origin, s: u32, r0: u32, c0: u32, ob: OutBases) {
  coopStoreT(c, &cscratch[s * 256u], 16u);
  workgroupBarrier();
  let lane = o.tid % 32u;
  let row = lane / 2u;
  let col = (lane % 2u) * 8u;
  let e = s * 256u + row * 16u + col;
  let back = 1.0 / COOP_W_SCALE;
  let v0 = vec4<f32>(cscratch[e], cscratch[e + 1u], cscratch[e + 2u], cscratch[e + 3u]) * back;
  let v1 = vec4<f32>(cscratch[e + 4u], cscratch[e + 5u], cscratch[e + 6u], cscratch[e + 7u]) * back;
  let gr = o.row0 + r0 + row;
  let gc = o.col0 + c0 + col;
  store_quad_e(gr, gc, v0, epi4(gc, ob), ob);
  store_quad_e(gr, gc + 4u, v1, epi4(gc + 4u, ob), ob);
  workgroupBarrier();
}

// The B tile's 16 x 16 block from column c: its hi half, or its lo half.
fn coop_b_hi(c: u32) -> coop_mat16x16<f16, B> {
  return coopLoadT<coop_mat16x16<f16, B>>(&cb_hi[c], CB_STRIDE);
}

fn coop_b_lo(c: u32) -> coop_mat16x16<f16, B> {
  return coopLoadT<coop_mat16x16<f16, B>>(&cb_lo[c], CB_STRIDE);
}

// acc + a b over one k-step from the halves: a_hi b_hi + a_hi b_lo + a_lo b_hi.
fn mma3(ah: coop_mat16x16<f16, A>, al: coop_mat16x16<f16, A>, bh: coop_mat16x16<f16, B>, bl: coop_mat16x16<f16, B>,
        acc: coop_mat16x16<f32, C>) -> coop_mat16x16<f32, C> {
  return coopMultiplyAdd(al, bh, coopMultiplyAdd(ah, bl, coopMultiplyAdd(ah, bh, acc)));
}

@compute @workgroup_size(256, 1, 1)
fn dense_coop(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
  let o = tile_origin(wid, lid, CT_ROWS, CT_COLS, 256u);
  let s = o.tid / 32u;
  let ra = (s / 2u) * 32u;
  let cb = (s % 2u) * 64u;
  let a0 = ra * CA_STRIDE;
  let a1 = (ra + 16u) * CA_STRIDE;
  var c00 = coop_mat16x16<f32, C>();
  var c01 = coop_mat16x16<f32, C>();
  var c02 = coop_mat16x16<f32, C>();
  var c03 = coop_mat16x16<f32, C>();
  var c10 = coop_mat16x16<f32, C>();
  var c11 = coop_mat16x16<f32, C>();
  var c12 = coop_mat16x16<f32, C>();
  var c13 = coop_mat16x16<f32, C>();
  var q = coop_reads(o, 0u);
  for (var kt = 0u; kt < p.k; kt += 16u) {
    coop_store_tiles(o.tid, q);
    workgroupBarrier();
    if (kt + 16u < p.k) {
      q = coop_reads(o, kt + 16u);
    }
    let ah0 = coopLoadT<coop_mat16x16<f16, A>>(&ca_hi[a0], CA_STRIDE);
    let al0 = coopLoadT<coop_mat16x16<f16, A>>(&ca_lo[a0], CA_STRIDE);
    let ah1 = coopLoadT<coop_mat16x16<f16, A>>(&ca_hi[a1], CA_STRIDE);
    let al1 = coopLoadT<coop_mat16x16<f16, A>>(&ca_lo[a1], CA_STRIDE);
    let bh0 = coop_b_hi(cb);
    let bl0 = coop_b_lo(cb);
    c00 = mma3(ah0, al0, bh0, bl0, c00);
    c10 = mma3(ah1, al1, bh0, bl0, c10);
    let bh1 = coop_b_hi(cb + 16u);
    let bl1 = coop_b_lo(cb + 16u);
    c01 = mma3(ah0, al0, bh1, bl1, c01);
    c11 = mma3(ah1, al1, bh1, bl1, c11);
    let bh2 = coop_b_hi(cb + 32u);
    let bl2 = coop_b_lo(cb + 32u);
    c02 = mma3(ah0, al0, bh2, bl2, c02);
    c12 = mma3(ah1, al1, bh2, bl2, c12);
    let bh3 = coop_b_hi(cb + 48u);
    let bl3 = coop_b_lo(cb + 48u);
    c03 = mma3(ah0, al0, bh3, bl3, c03);
    c13 = mma3(ah1, al1, bh3, bl3, c13);
    workgroupBarrier();
  }
  let ob = out_bases(o.z);
  coop_out(c00, o, s, ra, cb, ob);
  coop_out(c01, o, s, ra, cb + 16u, ob);
  coop_out(c02, o, s, ra, cb + 32u, ob);
  coop_out(c03, o, s, ra, cb + 48u, ob);
  coop_out(c10, o, s, ra + 16u, cb, ob);
  coop_out(c11, o, s, ra + 16u, cb + 16u, ob);
  coop_out(c12, o, s, ra + 16u, cb + 32u, ob);
  coop_out(c13, o, s, ra + 16u, cb + 48u, ob);
}

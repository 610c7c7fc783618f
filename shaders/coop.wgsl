// Dense layers on tensor cores at float32-level accuracy (coop_split.wgsl: the f16 pairs), for
// the layers the host gives them (`--tensor-split-rows-from`, gpu.rs); after mlp.wgsl, dense.wgsl
// (whose input reads `load_x4`, `load_w4`, output map `epi4` and stores `store_quad_e` this reuses)
// and coop_split.wgsl.
//
// A workgroup: 256 invocations, 8 subgroups of 32; a 128 x 128 tile; k in steps of 16, staged as
// f16 pairs in workgroup memory with the next step's reads in registers meanwhile. Subgroup s takes
// tile rows 32 (s / 2) .. +31 and columns 64 (s % 2) .. +63: 2 x 4 blocks of 16 x 16, one
// accumulator each.

const CT_ROWS: u32 = 128u;
const CT_COLS: u32 = 128u;
// f16 between the B tile's rows (128 columns, padded likewise)
const CB_STRIDE: u32 = 136u;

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

fn coop_store_tiles(t: u32, q: CoopReads) {
  split_a_rows(t, q.a0, q.a1);
  let bk = t / 32u;
  let bc = (t % 32u) * 4u;
  split_b(bk * CB_STRIDE + bc, q.b0, p.coop_scale);
  split_b((bk + 8u) * CB_STRIDE + bc, q.b1, p.coop_scale);
}

// One accumulated block out: through the subgroup's scratch, scaled back, then the layer's output
// map and stores, lane l taking block row l / 2, columns 8 (l % 2) .. +7. Every invocation of the
// workgroup calls it (its barriers).
fn coop_out(c: coop_mat16x16<f32, C>, o: Origin, s: u32, r0: u32, c0: u32, ob: OutBases) {
  let lane = o.tid % 32u;
  let e = coop_to_lanes(c, s, lane);
  let row = lane / 2u;
  let col = (lane % 2u) * 8u;
  let back = 1.0 / p.coop_scale;
  let v0 = vec4<f32>(cscratch[e], cscratch[e + 1u], cscratch[e + 2u], cscratch[e + 3u]) * back;
  let v1 = vec4<f32>(cscratch[e + 4u], cscratch[e + 5u], cscratch[e + 6u], cscratch[e + 7u]) * back;
  let gr = o.row0 + r0 + row;
  let gc = o.col0 + c0 + col;
  store_quad_e(gr, gc, v0, epi4(gc, ob), ob);
  store_quad_e(gr, gc + 4u, v1, epi4(gc + 4u, ob), ob);
  workgroupBarrier();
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
    let ah0 = coop_a_hi(a0);
    let al0 = coop_a_lo(a0);
    let ah1 = coop_a_hi(a1);
    let al1 = coop_a_lo(a1);
    let bh0 = coop_b_hi(cb, CB_STRIDE);
    let bl0 = coop_b_lo(cb, CB_STRIDE);
    c00 = mma3(ah0, al0, bh0, bl0, c00);
    c10 = mma3(ah1, al1, bh0, bl0, c10);
    let bh1 = coop_b_hi(cb + 16u, CB_STRIDE);
    let bl1 = coop_b_lo(cb + 16u, CB_STRIDE);
    c01 = mma3(ah0, al0, bh1, bl1, c01);
    c11 = mma3(ah1, al1, bh1, bl1, c11);
    let bh2 = coop_b_hi(cb + 32u, CB_STRIDE);
    let bl2 = coop_b_lo(cb + 32u, CB_STRIDE);
    c02 = mma3(ah0, al0, bh2, bl2, c02);
    c12 = mma3(ah1, al1, bh2, bl2, c12);
    let bh3 = coop_b_hi(cb + 48u, CB_STRIDE);
    let bl3 = coop_b_lo(cb + 48u, CB_STRIDE);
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

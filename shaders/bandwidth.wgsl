// Memory bandwidth probes (`triage bench memory`): plain streaming kernels over one large
// buffer, to tell what the platform gives (memory type, page size, the driver's code for
// storage buffers) from what the scoring kernels' access patterns give.
// A buffer is n4 vec4s. The 1-D kernels take ITEMS vec4s per invocation, grid-strided (vec4 g,
// g + T, g + 2T, g + 3T for T invocations in all), so that each warp instruction touches
// consecutive vec4s. The pattern written and checked: vec4 i holds (4i + c) mod 7 in lane c.

struct Probe { n4: u32, rows: u32, _a: u32, _b: u32 }

@group(0) @binding(0) var<uniform> pb: Probe;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> sums: array<f32>;

const ITEMS: u32 = 4u;

fn pattern(i: u32) -> vec4<f32> {
  let b = (i % 7u) * 4u;
  return vec4<f32>(f32(b % 7u), f32((b + 1u) % 7u), f32((b + 2u) % 7u), f32((b + 3u) % 7u));
}

// An invocation's index among all T and T, for a grid of (x, y) workgroups of 256.
fn linear(wid: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> vec2<u32> {
  return vec2<u32>((wid.y * nwg.x + wid.x) * 256u + lid.x, nwg.x * nwg.y * 256u);
}

@compute @workgroup_size(256, 1, 1)
fn probe_write(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let g = linear(wid, lid, nwg);
  for (var j = 0u; j < ITEMS; j++) {
    let i = g.x + j * g.y;
    if (i < pb.n4) { dst[i] = pattern(i); }
  }
}

@compute @workgroup_size(256, 1, 1)
fn probe_copy(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let g = linear(wid, lid, nwg);
  for (var j = 0u; j < ITEMS; j++) {
    let i = g.x + j * g.y;
    if (i < pb.n4) { dst[i] = src[i]; }
  }
}

var<workgroup> red: array<f32, 256>;

// Every vec4 read (all ITEMS issued before they are added), summed per workgroup into
// sums[workgroup]: the host adds those and compares with the pattern's closed-form total.
@compute @workgroup_size(256, 1, 1)
fn probe_read(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
  let g = linear(wid, lid, nwg);
  var v: array<vec4<f32>, ITEMS>;
  for (var j = 0u; j < ITEMS; j++) {
    let i = g.x + j * g.y;
    v[j] = select(vec4<f32>(0.0), src[min(i, pb.n4 - 1u)], i < pb.n4);
  }
  var acc = vec4<f32>(0.0);
  for (var j = 0u; j < ITEMS; j++) { acc += v[j]; }
  red[lid.x] = acc.x + acc.y + acc.z + acc.w;
  workgroupBarrier();
  for (var s = 128u; s > 0u; s >>= 1u) {
    if (lid.x < s) { red[lid.x] += red[lid.x + s]; }
    workgroupBarrier();
  }
  if (lid.x == 0u) { sums[wid.y * nwg.x + wid.x] = red[0]; }
}

// The dense kernels' store pattern (dense.wgsl `store_block`): the buffer as rows of 64 vec4s
// (256 floats, one member's hidden layer), a workgroup of 16 x 16 writing a 128-row x 32-vec4
// tile, invocation (x, y) rows 8y..8y+7 at vec4 columns x and x + 16 of the tile. Row r's vec4 q
// holds (r mod 65536, q, r / 65536, 1).
@compute @workgroup_size(16, 16, 1)
fn probe_tile_store(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
  let q0 = wid.x * 32u + lid.x;
  let r0 = wid.y * 128u + lid.y * 8u;
  for (var j = 0u; j < 8u; j++) {
    let r = r0 + j;
    if (r < pb.rows) {
      let hi = f32(r >> 16u);
      let lo = f32(r & 0xffffu);
      dst[r * 64u + q0] = vec4<f32>(lo, f32(q0), hi, 1.0);
      dst[r * 64u + q0 + 16u] = vec4<f32>(lo, f32(q0 + 16u), hi, 1.0);
    }
  }
}

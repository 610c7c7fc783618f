// What the MLP kernels (dense.wgsl, fused.wgsl, and head.wgsl's 8-row blocks) share, prepended by the host: the layer
// flags and the activations (0 identity, 1 ReLU, 2 ELU, 3 SiLU, 4 tanh).

// input standardisation; output affine map; input clipping; outputs written as vec4s (dense.wgsl:
// the output's rows and offsets are whole vec4s)
const FLAG_IN_NORM: u32 = 1u;
const FLAG_OUT_AFFINE: u32 = 2u;
const FLAG_CLIP: u32 = 4u;
const FLAG_OUT_VEC4: u32 = 8u;

fn expm1_(v: f32) -> f32 {
  if (abs(v) < 0.01) {
    return v * (1.0 + v * (0.5 + v * (1.0 / 6.0)));
  }
  return exp(v) - 1.0;
}

// The activation a pipeline is built for (the host's per-layer pipelines of dense.wgsl: a
// constant, so that each output's activation compiles to straight-line code, not a switch on a
// uniform between every two outputs); ACT_RUNTIME: the `a` of each call (the fused kernel, whose
// layers differ, and pipelines built with `--runtime-activation`).
const ACT_RUNTIME: u32 = 255u;
override ACT: u32 = 255u;

fn activate(v: f32, a: u32) -> f32 {
  switch select(a, ACT, ACT != ACT_RUNTIME) {
    case 1u: { return max(v, 0.0); }
    case 2u: { if (v > 0.0) { return v; } return expm1_(v); }
    case 3u: { return v / (1.0 + exp(-v)); }
    case 4u: { return tanh(clamp(v, -15.0, 15.0)); }
    default: { return v; }
  }
}

// 8 rows (r0..r0+7) of one quad of columns (c..c+3): q[i] is row r0 + i (fused.wgsl, head.wgsl).
struct Rows8 {
  r0: vec4<f32>, r1: vec4<f32>, r2: vec4<f32>, r3: vec4<f32>,
  r4: vec4<f32>, r5: vec4<f32>, r6: vec4<f32>, r7: vec4<f32>,
}

// One k of those rows: the rows' values lo (rows 0-3) and hi (4-7), the columns' b.
fn rows8_fma(q: ptr<function, Rows8>, lo: vec4<f32>, hi: vec4<f32>, b: vec4<f32>) {
  (*q).r0 = fma(vec4<f32>(lo.x), b, (*q).r0);
  (*q).r1 = fma(vec4<f32>(lo.y), b, (*q).r1);
  (*q).r2 = fma(vec4<f32>(lo.z), b, (*q).r2);
  (*q).r3 = fma(vec4<f32>(lo.w), b, (*q).r3);
  (*q).r4 = fma(vec4<f32>(hi.x), b, (*q).r4);
  (*q).r5 = fma(vec4<f32>(hi.y), b, (*q).r5);
  (*q).r6 = fma(vec4<f32>(hi.z), b, (*q).r6);
  (*q).r7 = fma(vec4<f32>(hi.w), b, (*q).r7);
}

// What the dense kernels (dense.wgsl) read, prepended by the host: the layer flags and the
// activations (0 identity, 1 ReLU, 2 ELU, 3 SiLU, 4 tanh).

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

// The activation a pipeline is built for: a constant of the host's per-layer pipelines, so that
// each output's activation compiles to straight-line code, not a switch on a uniform between
// every two outputs.
override ACT: u32;

fn activate(v: f32) -> f32 {
  switch ACT {
    case 1u: { return max(v, 0.0); }
    case 2u: { if (v > 0.0) { return v; } return expm1_(v); }
    case 3u: { return v / (1.0 + exp(-v)); }
    case 4u: { return tanh(clamp(v, -15.0, 15.0)); }
    default: { return v; }
  }
}

//! The weights packed into one buffer, and the parameter blocks the kernels read.

use super::MAX_ACTIVE_DIMS;
use crate::model::Mlp;
use bytemuck::{Pod, Zeroable};

/// Invocations of a workgroup of the 16-row ensemble head (`ensemble_head`).
pub(super) const HEAD_INVOCATIONS: usize = 256;
/// Floats of zeros after the packed weights, so that no vec4 read of the last weights runs past
/// the buffer.
pub(super) const WEIGHT_TAIL: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
pub(super) struct DenseParams {
    pub m: u32,
    pub k: u32,
    pub n: u32,
    pub act: u32,
    pub x_stride: u32,
    pub x_member: u32,
    pub y_stride: u32,
    pub y_member: u32,
    pub w_off: u32,
    pub w_member: u32,
    pub b_off: u32,
    pub b_member: u32,
    pub in_shift_off: u32,
    pub in_scale_off: u32,
    pub in_member: u32,
    pub flags: u32,
    pub out_scale_off: u32,
    pub out_shift_off: u32,
    pub out_member: u32,
    pub clip: f32,
    pub y_off: u32,
    pub w_stride: u32,
    pub _pad: [u32; 6],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
pub(super) struct MiscParams {
    pub n: u32,
    pub obs_dim: u32,
    pub a_dim: u32,
    pub act_dim: u32,
    pub members: u32,
    pub g_count: u32,
    pub active_off: u32,
    pub mean_off: u32,
    pub whiten_off: u32,
    pub g_mult_off: u32,
    pub ens_stride: u32,
    pub has_prev: u32,
    pub recover_rule: u32,
    pub dampen_rule: u32,
    pub tau_alea: f32,
    pub tau_epis: f32,
    pub keep: f32,
    pub out_stride: u32,
    /// 1 where the step's per-row gates were uploaded (a population, or gate hysteresis).
    pub has_rows: u32,
    /// 1 where the shared step's recovered sensor offsets were given (`sense` writes o_rec).
    pub has_rec: u32,
}

/// The ensemble head's parameter block (`Head` in head.wgsl), fixed for the run.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
pub(super) struct HeadParams {
    pub kin: u32,
    pub members: u32,
    pub quads: u32,
    pub slices: u32,
    pub x_stride4: u32,
    pub x_member4: u32,
    pub w_off4: u32,
    pub b_off: u32,
    pub _pad1: u32,
    /// The head's outputs (columns of the folded weights).
    pub cols: u32,
    /// Where, in the weight buffer, column c's active dim (its index in A) lies, as a float.
    pub cols_off: u32,
    pub _pad: u32,
}

/// Where the ensemble head's folded weights lie in the weight buffer, and which of the mean
/// prediction's outputs (indices into A) their columns are.
pub(super) struct HeadWeights {
    pub kin: usize,
    pub quads: usize,
    pub w_off: u32,
    pub b_off: u32,
    pub cols: usize,
    pub cols_off: u32,
}

impl HeadWeights {
    /// The head kernels' parameters for these weights (`slices` for `ensemble_head`).
    pub(super) fn params(&self, members: usize, cap: usize) -> HeadParams {
        HeadParams {
            kin: self.kin as u32,
            members: members as u32,
            quads: self.quads as u32,
            slices: (HEAD_INVOCATIONS / (4 * self.quads)) as u32,
            x_stride4: (self.kin / 4) as u32,
            x_member4: (cap * self.kin / 4) as u32,
            w_off4: self.w_off / 4,
            b_off: self.b_off,
            _pad1: 0,
            cols: self.cols as u32,
            cols_off: self.cols_off,
            _pad: 0,
        }
    }
}

/// Whether the ensemble head (`ensemble_head`) can stand for the last layer of these members
/// and the epistemic kernel: a hidden layer before it whose width is whole vec4s, an identity
/// last activation, and at most [`MAX_ACTIVE_DIMS`] outputs.
pub(super) fn head_fits(members: &[&Mlp]) -> bool {
    let first = members[0];
    let Some(last) = first.layers.last() else { return false };
    first.layers.len() >= 2 && last.activation == crate::model::Activation::Identity && last.inputs.is_multiple_of(4) && last.outputs <= MAX_ACTIVE_DIMS
}

/// Packs the ensemble head's folded weights (f64 on the host, then f32): the members' last
/// layers stacked by input, each scaled by its output scale and 1/K, columns padded to whole
/// vec4s; and the bias, the mean over members of `b_z * s_z + t_z`. Only the outputs `cols`
/// (indices into A), in that order: every output for the mean prediction, the distinct reliable
/// dims G where only the epistemic score is wanted.
pub(super) fn pack_head(p: &mut Packer, members: &[&Mlp], cols: &[usize]) -> HeadWeights {
    let kf = members.len() as f64;
    // each member cut down to the outputs `cols`, in their order (the CPU backend's cut)
    let members: Vec<Mlp> = members.iter().map(|m| m.select_outputs(cols)).collect();
    let kin = members[0].layers.last().expect("head_fits: at least two layers").inputs;
    let n = cols.len();
    let quads = n.div_ceil(4);
    let mut w = vec![0.0f32; members.len() * kin * quads * 4];
    let mut c = vec![0.0f64; n];
    for (z, m) in members.iter().enumerate() {
        let l = m.layers.last().expect("head_fits: at least two layers");
        let scale = |j: usize| m.output_denorm.as_ref().map_or(1.0, |d| d.scale[j] as f64);
        let shift = |j: usize| m.output_denorm.as_ref().map_or(0.0, |d| d.shift[j] as f64);
        for kk in 0..kin {
            for j in 0..n {
                w[(z * kin + kk) * quads * 4 + j] = (l.weight[kk * n + j] as f64 * scale(j) / kf) as f32;
            }
        }
        for (j, cj) in c.iter_mut().enumerate() {
            *cj += (l.bias[j] as f64 * scale(j) + shift(j)) / kf;
        }
    }
    let w_off = p.push_aligned(&w);
    let b_off = p.push(&c.iter().map(|&v| v as f32).collect::<Vec<_>>());
    let cols_off = p.push(&cols.iter().map(|&j| j as f32).collect::<Vec<_>>());
    HeadWeights { kin, quads, w_off, b_off, cols: n, cols_off }
}

/// Packs all weights into one f32 array and remembers offsets.
#[derive(Default)]
pub(super) struct Packer {
    pub data: Vec<f32>,
}

impl Packer {
    /// Pushes `v` at an offset that is a multiple of 4 floats (a whole vec4).
    pub(super) fn push_aligned(&mut self, v: &[f32]) -> u32 {
        while !self.data.len().is_multiple_of(4) {
            self.data.push(0.0);
        }
        self.push(v)
    }

    pub(super) fn push(&mut self, v: &[f32]) -> u32 {
        let off = self.data.len() as u32;
        self.data.extend_from_slice(v);
        off
    }
}

/// Offsets of one stacked layer (all members) in the weight buffer.
pub(super) struct StackedLayer {
    pub k: usize,
    pub n: usize,
    /// Floats between weight rows: `n` rounded up to a multiple of 4 (zero columns after `n`).
    pub w_stride: usize,
    pub act: u32,
    pub w_off: u32,
    pub b_off: u32,
    pub norm: Option<(u32, u32, Option<f32>)>,
    pub denorm: Option<(u32, u32)>,
}

/// The layer flags of mlp.wgsl: input standardisation, output affine map, input clipping, vec4
/// output stores (dense.wgsl).
pub(super) const FLAG_IN_NORM: u32 = 1;
pub(super) const FLAG_OUT_AFFINE: u32 = 2;
pub(super) const FLAG_CLIP: u32 = 4;
pub(super) const FLAG_OUT_VEC4: u32 = 8;

/// A stacked layer's input standardisation and output map, as a dispatch starting at member
/// `start` reads them: the flags, and the offsets of member `start`'s shift and scale vectors.
pub(super) struct LayerMaps {
    pub flags: u32,
    pub in_shift: u32,
    pub in_scale: u32,
    pub clip: f32,
    pub out_scale: u32,
    pub out_shift: u32,
}

impl StackedLayer {
    pub(super) fn maps(&self, start: u32) -> LayerMaps {
        let mut m = LayerMaps { flags: 0, in_shift: 0, in_scale: 0, clip: 0.0, out_scale: 0, out_shift: 0 };
        if let Some((sh, sc, clip)) = self.norm {
            m.flags |= FLAG_IN_NORM;
            m.in_shift = sh + start * self.k as u32;
            m.in_scale = sc + start * self.k as u32;
            if let Some(c) = clip {
                m.flags |= FLAG_CLIP;
                m.clip = c;
            }
        }
        if let Some((sc, sh)) = self.denorm {
            m.flags |= FLAG_OUT_AFFINE;
            m.out_scale = sc + start * self.n as u32;
            m.out_shift = sh + start * self.n as u32;
        }
        m
    }
}

/// Stacks the same layer of several same-shaped MLPs. `expand` maps member input columns
/// to wider ones (zero rows elsewhere), used to feed the full observation to the ensemble.
pub(super) fn stack_layers(p: &mut Packer, members: &[&Mlp], expand: Option<(&[usize], usize)>) -> Vec<StackedLayer> {
    let first = members[0];
    let mut out = Vec::new();
    for (li, layer0) in first.layers.iter().enumerate() {
        let k_native = layer0.inputs;
        let (k, map): (usize, Vec<usize>) = match (li, expand) {
            (0, Some((cols, width))) => (width, cols.to_vec()),
            _ => (k_native, (0..k_native).collect()),
        };
        let n = layer0.outputs;
        let ws = n.div_ceil(4) * 4;
        let mut w = Vec::with_capacity(members.len() * k * ws);
        let mut b = Vec::with_capacity(members.len() * n);
        for m in members {
            let l = &m.layers[li];
            let mut wm = vec![0.0f32; k * ws];
            for (src, &dst) in map.iter().enumerate() {
                wm[dst * ws..dst * ws + n].copy_from_slice(&l.weight[src * n..(src + 1) * n]);
            }
            w.extend(wm);
            b.extend_from_slice(&l.bias);
        }
        let w_off = p.push_aligned(&w);
        let b_off = p.push(&b);
        let norm = if li == 0 {
            first.input_norm.as_ref().map(|n0| {
                let mut sh = Vec::new();
                let mut sc = Vec::new();
                for m in members {
                    let nm = m.input_norm.as_ref().expect("validated: all members alike");
                    let mut s = vec![0.0f32; k];
                    let mut c = vec![0.0f32; k];
                    for (src, &dst) in map.iter().enumerate() {
                        s[dst] = nm.shift[src];
                        c[dst] = nm.scale[src];
                    }
                    sh.extend(s);
                    sc.extend(c);
                }
                (p.push(&sh), p.push(&sc), n0.clip)
            })
        } else {
            None
        };
        let denorm = if li + 1 == first.layers.len() {
            first.output_denorm.as_ref().map(|_| {
                let mut sc = Vec::new();
                let mut sh = Vec::new();
                for m in members {
                    let d = m.output_denorm.as_ref().expect("validated: all members alike");
                    sc.extend_from_slice(&d.scale);
                    sh.extend_from_slice(&d.shift);
                }
                (p.push(&sc), p.push(&sh))
            })
        } else {
            None
        };
        out.push(StackedLayer { k, n, w_stride: ws, act: layer0.activation.code(), w_off, b_off, norm, denorm });
    }
    out
}

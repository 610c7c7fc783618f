//! Each MLP layer's dispatch: its parameter block and the kernels it may run on, each with its
//! pipeline and bind group.

use super::kernels::{fixed_kernel, h100_choices, Kernel, LayerShape, Tiles};
use super::pack::{DenseParams, StackedLayer, FLAG_OUT_VEC4};
use super::pipelines::{bind, pipeline_with, uniform, ShaderBuild};

/// One dense-layer dispatch (possibly batched over members).
pub(super) struct LayerPass {
    pub(super) params: DenseParams,
    pub(super) uniform: wgpu::Buffer,
    pub(super) out_cols: u32,
    pub(super) members: u32,
    /// The kernels the layer may run on, each with its pipeline (built for the layer's
    /// activation) and bind group: one, or with `Tiles::H100` every kernel the rules may pick.
    pub(super) kernels: Vec<(Kernel, wgpu::ComputePipeline, wgpu::BindGroup)>,
    /// With `Tiles::H100`: the layer's shape, from which the kernel is chosen per call.
    pub(super) h100: Option<LayerShape>,
    /// The layer's place in its MLP (1 for the first), for the profile's labels.
    pub(super) layer: usize,
    /// Where the ensemble's members are split over dispatches: the first and last member (from
    /// 1) this one runs, for the profile's labels.
    pub(super) member_range: Option<(usize, usize)>,
}

/// What building one MLP's layer dispatches needs: the device, its limits, the packed weights,
/// the capacity, the kernel choice and the dense pipelines built so far.
pub(super) struct LayerBuilder<'a> {
    pub(super) device: &'a wgpu::Device,
    pub(super) limits: wgpu::Limits,
    pub(super) weights: &'a wgpu::Buffer,
    pub(super) cap: usize,
    pub(super) tiles: Tiles,
    pub(super) build: ShaderBuild,
    pub(super) dense_src: String,
    /// One pipeline per kernel and activation (the activation a constant of the build).
    pub(super) built: std::collections::HashMap<(Kernel, u32), wgpu::ComputePipeline>,
}

impl LayerBuilder<'_> {
    /// The pipeline of kernel `k` for activation `act`, built on first use.
    fn pipe(&mut self, k: Kernel, act: u32) -> wgpu::ComputePipeline {
        let (device, src, build) = (self.device, &self.dense_src, self.build);
        self.built
            .entry((k, act))
            .or_insert_with(|| {
                let mut constants = k.constants();
                constants.push(("ACT", act as f64));
                pipeline_with(device, src, k.entry(), build, &constants)
            })
            .clone()
    }

    /// One dispatch per layer of members `chunk = (start, count)` of `layers`: the first reads
    /// `first_in` (rows `first_stride` apart), layer i writes `outs[i]`, and the last writes
    /// `final_out` (rows `stride` apart, member `start`'s first) where given.
    pub(super) fn passes(
        &mut self,
        layers: &[StackedLayer],
        first_in: &wgpu::Buffer,
        first_stride: usize,
        outs: &[wgpu::Buffer],
        final_out: Option<(&wgpu::Buffer, usize)>,
        chunk: (usize, usize),
    ) -> Vec<LayerPass> {
        let (start, members) = chunk;
        let cap = self.cap;
        let sets2 = Kernel::Vec4Sets2.fits(&self.limits);
        let mut passes = Vec::with_capacity(layers.len());
        for (i, l) in layers.iter().enumerate() {
            let last = i + 1 == layers.len();
            let (x, xs, xm) = if i == 0 { (first_in, first_stride, 0) } else { (&outs[i - 1], layers[i - 1].n, cap * layers[i - 1].n) };
            let (y, y_off) = match (last, final_out) {
                (true, Some((buf, stride))) => (buf, start * stride),
                _ => (&outs[i], 0),
            };
            let s = start as u32;
            let maps = l.maps(s);
            // the kernels that write 4 consecutive columns store them as one vec4 where the
            // output's rows and offset are whole vec4s
            let out_vec4 = if l.n % 4 == 0 && y_off % 4 == 0 { FLAG_OUT_VEC4 } else { 0 };
            let params = DenseParams {
                m: 0,
                k: l.k as u32,
                n: l.n as u32,
                act: l.act,
                x_stride: xs as u32,
                x_member: xm as u32,
                y_stride: l.n as u32,
                y_member: (cap * l.n) as u32,
                w_off: l.w_off + s * (l.k * l.w_stride) as u32,
                w_member: (l.k * l.w_stride) as u32,
                w_stride: l.w_stride as u32,
                b_off: l.b_off + s * l.n as u32,
                b_member: l.n as u32,
                in_shift_off: maps.in_shift,
                in_scale_off: maps.in_scale,
                in_member: l.k as u32,
                flags: maps.flags | out_vec4,
                clip: maps.clip,
                out_scale_off: maps.out_scale,
                out_shift_off: maps.out_shift,
                out_member: l.n as u32,
                y_off: y_off as u32,
                ..Default::default()
            };
            let ubuf = uniform(self.device, "dense params", std::mem::size_of::<DenseParams>() as u64);
            let whole_vec4s = l.k % 4 == 0 && xs % 4 == 0 && xm % 4 == 0;
            let shape = LayerShape { k: l.k, n: l.n, members, whole_vec4s, sets2 };
            let h100 = (self.tiles == Tiles::H100).then_some(shape);
            let chosen = h100.map_or_else(|| vec![fixed_kernel(self.tiles, shape)], h100_choices);
            let kernels = chosen
                .into_iter()
                .map(|k| {
                    let pipe = self.pipe(k, l.act);
                    // the vec4 kernels read the weights and the input as vec4 arrays (bindings
                    // 4, 5); all but the scalar 64 x 64 kernel may store vec4s (binding 6, y again)
                    let bind = match k {
                        Kernel::Tile64 => bind(self.device, &pipe, &[(0, &ubuf), (1, self.weights), (2, x), (3, y)]),
                        k if k.reads_vec4() => bind(self.device, &pipe, &[(0, &ubuf), (1, self.weights), (4, self.weights), (5, x), (3, y), (6, y)]),
                        _ => bind(self.device, &pipe, &[(0, &ubuf), (1, self.weights), (2, x), (3, y), (6, y)]),
                    };
                    (k, pipe, bind)
                })
                .collect();
            passes.push(LayerPass { params, uniform: ubuf, out_cols: l.n as u32, members: members as u32, kernels, h100, layer: i + 1, member_range: None });
        }
        passes
    }
}

# The f16 split of the tensor-core kernels (shaders/coop_split.wgsl) in emulation: a 4096 x 256 x 256
# product of SiLU outputs and weights ~ N(0, 1/16), against the same float32 inputs multiplied in
# float64; the split's products are exact here and its sums float64, so what it shows is the
# split's own representation error, next to a float32 matmul's. Run: python3 scripts/split_error.py
import numpy as np
rng=np.random.default_rng(1)
M,K,N=4096,256,256
x=rng.normal(0,1.5,(M,K)); a=(x/(1+np.exp(-x)))   # SiLU outputs
w=rng.normal(0,1/16,(K,N))
ref=a@w                                            # f64
a32=a.astype(np.float32); w32=w.astype(np.float32)
f32=(a32@w32).astype(np.float64)                   # float32 inputs, f32 sums (BLAS)
def split(v,scale=1.0):
    v=(v*scale).astype(np.float32)
    hi=v.astype(np.float16); lo=(v-hi.astype(np.float32)).astype(np.float16)
    return hi.astype(np.float64),lo.astype(np.float64)
sc=2.0**(14-np.ceil(np.log2(np.abs(w32).max())))   # gpu.rs coop_scale
ah,al=split(a32); bh,bl=split(w32,sc)
sp=((ah@bh+ah@bl+al@bh)/sc)
ref32=a32.astype(np.float64)@w32.astype(np.float64)  # exact for the f32 inputs
for name,v in [("f32 matmul",f32),("3xf16 split",sp)]:
    e=np.abs(v-ref32); print(f"{name}: max abs {e.max():.2e}, max rel to |a||w| {np.max(e/(np.abs(a32)@np.abs(w32))):.2e}, median rel {np.median(e/np.maximum(np.abs(ref32),1e-3)):.2e}")
ah,al=split(a32); bh,bl=split(w32,1.0)
sp1=(ah@bh+ah@bl+al@bh)
e=np.abs(sp1-ref32); print(f"unscaled split: max abs {e.max():.2e}, max rel to |a||w| {np.max(e/(np.abs(a32)@np.abs(w32))):.2e}")

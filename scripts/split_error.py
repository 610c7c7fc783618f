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
def flush(h,ftz):
    # f16 values as float64, subnormals zeroed where ftz
    h=h.astype(np.float64)
    if ftz: h[np.abs(h)<2.0**-14]=0
    return h
def split(v,scale=1.0,ftz=False):
    v=(v*scale).astype(np.float32)
    hi=flush(v.astype(np.float16),ftz); lo=flush((v-hi.astype(np.float32)).astype(np.float16),ftz)
    return hi,lo
def coop_scale(w,top=14):                            # gpu.rs coop_scale (top 14)
    return 2.0**(top-np.ceil(np.log2(np.abs(w).max())))
sc=coop_scale(w32)
ah,al=split(a32); bh,bl=split(w32,sc)
sp=((ah@bh+ah@bl+al@bh)/sc)
ref32=a32.astype(np.float64)@w32.astype(np.float64)  # exact for the f32 inputs
for name,v in [("f32 matmul",f32),("3xf16 split",sp)]:
    e=np.abs(v-ref32); print(f"{name}: max abs {e.max():.2e}, max rel to |a||w| {np.max(e/(np.abs(a32)@np.abs(w32))):.2e}, median rel {np.median(e/np.maximum(np.abs(ref32),1e-3)):.2e}")
ah,al=split(a32); bh,bl=split(w32,1.0)
sp1=(ah@bh+ah@bl+al@bh)
e=np.abs(sp1-ref32); print(f"unscaled split: max abs {e.max():.2e}, max rel to |a||w| {np.max(e/(np.abs(a32)@np.abs(w32))):.2e}")
# Stop 40's guess for the failed parity on hardware: f16 subnormals flushed to zero (the lo halves
# of small activations lost), on a 512-row slice, as a fraction of the outputs' rms; and the
# variant with the lo halves scaled by 2^11 (experiments/results/h200/stop40/tensor/coop-scaled-lo.diff),
# which flushing leaves exact. On the H200 that variant failed as the committed split did, so
# flushing was not the cause.
a5=a32[:512]; ref5=a5.astype(np.float64)@w32.astype(np.float64); rms=np.sqrt(np.mean(ref5**2))
def committed(ftz):
    ah,al=split(a5,1.0,ftz); bh,bl=split(w32,sc,ftz)
    return (ah@bh+ah@bl+al@bh)/sc
def scaled_lo(ftz):
    s=coop_scale(w32,4)
    ah=flush(a5.astype(np.float16),ftz); al=flush(((a5-ah)*2048).astype(np.float16),ftz)
    ws=(w32*s).astype(np.float32); bh=flush(ws.astype(np.float16),ftz); bb=flush((bh*2048).astype(np.float16),ftz)
    bl=flush(((ws-bh)*2048).astype(np.float16),ftz)
    return (ah@bb+ah@bl+al@bh)/(s*2048)
for name,f in [("committed split",committed),("lo scaled by 2^11",scaled_lo)]:
    for ftz in (False,True):
        e=np.abs(f(ftz)-ref5); print(f"{name}, subnormals {'flushed' if ftz else 'kept'}: max abs error {e.max()/rms:.2e} of the rms")
# The suspect left: the tensor cores' f32 accumulation keeping p bits and truncating. Each mma
# modelled as RZ_p(C + A B) over a k-step of 16; "inside" chains the sums through C as the
# kernels did in stop 40's runs, "outside" sums each k-step from zero and adds it in f32 (mma3 now).
def rz(v,p):
    m,e=np.frexp(v); return np.ldexp(np.trunc(m*2.0**p)/2.0**p,e)
a6=a32[:64]; w6=w32[:,:64]; ref6=a6.astype(np.float64)@w6.astype(np.float64); rms6=np.sqrt(np.mean(ref6**2))
s6=coop_scale(w6)
ah,al=split(a6); bh,bl=split(w6,s6)
def mma(A,B,C,p): return rz(C+A@B,p)
def k_step(sl,C,p): return mma(al[:,sl],bh[sl],mma(ah[:,sl],bl[sl],mma(ah[:,sl],bh[sl],C,p),p),p)
for p in (24,20,18,16):
    inside=np.zeros(ref6.shape); outside=np.zeros(ref6.shape,np.float32)
    for k in range(0,K,16):
        sl=slice(k,k+16)
        inside=k_step(sl,inside,p)
        outside=(outside+k_step(sl,np.zeros(ref6.shape),p).astype(np.float32)).astype(np.float32)
    print(f"{p}-bit truncating accumulator: inside {np.abs(inside/s6-ref6).max()/rms6:.2e}, outside {np.abs(outside/s6-ref6).max()/rms6:.2e} of the rms")

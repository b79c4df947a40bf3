"""Variants of the histogram (float32 samples, Z-ordered pixels) on 4,000 pixels of the saved
arguments; run prepare_1m.py first.  hist_variant.py patches the histogram before 838f1c1 with switches.
python experiments/histogram/variants.py"""
import sys, time, numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
import hist_variant
H = hist_variant.load()
d = np.load("/tmp/p/hist_args.npz")
bins = H.RadialBins.from_edges(d["edges"])
n = len(d["pixels"]); sub = slice(n//2-2000, n//2+2000)
ref = None
for soa32, morton in [(False, False), (False, True), (True, False), (True, True)]:
    H.SOA32, H.MORTON = soa32, morton
    H.radial_histogram(d["pixels"][:64], d["samples"][:5000], d["power"][:5000], bins)
    t = time.perf_counter(); out = H.radial_histogram(d["pixels"][sub], d["samples"], d["power"], bins); dt = time.perf_counter()-t
    if ref is None: ref = out
    print(soa32, morton, "t %.2f" % dt, "maxrel %.2e" % (np.abs(out-ref).max()/np.abs(ref).max()), flush=True)

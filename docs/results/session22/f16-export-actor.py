# Writes a committed actor's weights in the probe's raw format (u32 layers; per layer u32 inp,
# u32 out, f32 weight (out, inp) row-major, f32 bias), for f16-inference-probe.rs.
#   python3 f16-export-actor.py policies/easy.safetensors easy.bin
import struct
import sys

from safetensors.numpy import load_file

weights = load_file(sys.argv[1])
layers = sorted({k.split(".")[1] for k in weights if k.startswith("actor.")})
with open(sys.argv[2], "wb") as f:
    f.write(struct.pack("<I", len(layers)))
    for name in layers:
        w, b = weights[f"actor.{name}.weight"], weights[f"actor.{name}.bias"]
        f.write(struct.pack("<II", w.shape[1], w.shape[0]))
        f.write(w.astype("<f4").tobytes())
        f.write(b.astype("<f4").tobytes())

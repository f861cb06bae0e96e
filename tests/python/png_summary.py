"""Size and ink of PNG figures, read with Pillow (an independent decoder).

stdin: {"paths": [...]}; stdout: [{"size": [w, h], "ink": fraction of non-white pixels}, ...]
"""
import json
import sys

from PIL import Image

out = []
for path in json.load(sys.stdin)["paths"]:
    img = Image.open(path).convert("RGB")
    pixels = img.getdata()
    ink = sum(1 for p in pixels if p != (255, 255, 255)) / (img.size[0] * img.size[1])
    out.append({"size": list(img.size), "ink": ink})
json.dump(out, sys.stdout)

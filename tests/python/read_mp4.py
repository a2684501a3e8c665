"""Reads an MP4 that liftrl wrote with ffmpeg (imageio-ffmpeg's bundled binary) and compares
its frames with the GIF of the same episode.

    python read_mp4.py episode.mp4 episode.gif

Prints JSON: what ffmpeg reports (codec, size, fps, duration), how many frames it decoded,
its error output for a full decode (empty when the stream is clean), and the mean absolute
difference (0..255) between each decoded frame and the GIF's frame at the same index.
tests/record.rs checks it.
"""
import json
import re
import subprocess
import sys

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np


def main():
    mp4, gif = sys.argv[1], sys.argv[2]
    exe = imageio_ffmpeg.get_ffmpeg_exe()
    errors = subprocess.run([exe, "-v", "error", "-i", mp4, "-f", "null", "-"], capture_output=True, text=True).stderr
    info = subprocess.run([exe, "-hide_banner", "-i", mp4], capture_output=True, text=True).stderr
    reader = imageio_ffmpeg.read_frames(mp4)
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]
    ref = iio.imread(gif, index=None)[..., :3]
    diffs = [float(np.abs(a.astype(int) - b.astype(int)).mean()) for a, b in zip(frames, ref)]
    stream = re.search(r"Video: (\w+)", info)
    print(json.dumps({
        "codec": stream.group(1) if stream else None,
        "size": [w, h],
        "fps": meta["fps"],
        "duration": meta["duration"],
        "frames": len(frames),
        "gif_frames": len(ref),
        "errors": errors.strip(),
        "diff_to_gif": diffs,
        "distinct": len({f.tobytes() for f in frames}),
    }))


if __name__ == "__main__":
    main()

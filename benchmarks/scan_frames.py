"""The frames a benchmark runs on: the given folder, or Waymo-sized ray-cast scans generated once."""
import tempfile

_generated = []  # kept alive until the process exits, then removed


def frames_dir(points, num_frames):
    """`points` when given; otherwise a temporary folder of `num_frames` generated `.npy` scans."""
    if points is not None:
        return points
    from pcdet_bevmae.demo import write_folder

    tmp = tempfile.TemporaryDirectory()
    _generated.append(tmp)
    write_folder(tmp.name, num_frames=num_frames, seed=0, fmt="npy", progress=False)
    return tmp.name

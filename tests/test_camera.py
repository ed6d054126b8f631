"""Camera core against the PyBullet frames: ray model, ground and sky pixels (spec §7.1)."""

import jax
import numpy as np
import pytest

from envs.maqc import camera


@pytest.mark.parametrize("name", ["camera_frames_n4.npz", "camera_frames_n7.npz"])
def test_ground_and_sky_match_the_fixture(fixtures_dir, name):
    f = np.load(fixtures_dir / name)
    s, n = f["rgba"].shape[:2]
    render = jax.jit(camera.render)
    total = wrong_class = 0
    worst_rel = 0.0
    code_off = parity_ok = parity_n = 0
    for k in range(s):
        eye, *_ = camera.camera_basis(f["drone_pos"][k].astype(np.float32), f["drone_quat"][k].astype(np.float32))
        np.testing.assert_allclose(eye, f["cam_eye"][k], atol=1e-6)
        rgba, zb, z = (np.asarray(x) for x in render(f["drone_pos"][k].astype(np.float32), f["drone_quat"][k].astype(np.float32)))
        seg = f["seg"][k]
        scene = (seg == 0) | (seg == -1)  # pixels whose truth is ground or sky
        ours_ground = np.isfinite(z)
        total += scene.sum()
        wrong_class += ((ours_ground != (seg == 0)) & scene).sum()
        g = (seg == 0) & ours_ground
        ref = f["depth_m"][k]
        worst_rel = max(worst_rel, float(np.max(np.abs(z[g] - ref[g]) / ref[g])))
        code_off += int((np.abs(rgba[..., 3][g].astype(int) - f["rgba"][k][..., 3][g].astype(int)) > 1).sum())
        # checker parity: our lit/shadow pair of the right square colour
        ref_rgb = f["rgba"][k][..., :3][g].astype(int)
        even = np.isin(ref_rgb[:, 0], [239, 222])
        ours_even = np.isin(rgba[..., 0][g], [239, 222])
        parity_ok += int((even == ours_even).sum())
        parity_n += int(g.sum())
        sky = (seg == -1) & ~ours_ground
        assert (rgba[sky][:, :3] == 255).all() and (rgba[sky][:, 3] == 254).all()
    assert wrong_class == 0, f"{wrong_class} of {total} ground/sky pixels misclassified"
    assert worst_rel <= 1e-4, worst_rel
    assert code_off == 0
    assert parity_ok / parity_n >= 0.999, parity_ok / parity_n

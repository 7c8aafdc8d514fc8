"""bench.py's report: each configuration's row, its ratios to the first's."""

import bench


def result(rays_per_s, mem, tested=True):
    r = {"overrides": {"N_coarse": 12, "N_fine": 24}, "iters": 900, "rays_per_s": rays_per_s}
    r["peak_step_mem_mib_4096"] = mem
    if tested:
        r.update(test_psnr=27.125, test_ssim=0.9004, render_s_per_image=0.5)
    return r


def test_a_row_gives_ratios_to_the_first_configuration():
    base = result(1000.0, 800.0) | {"render_s_per_image": 4.0}
    row = bench.report_row("occupancy", result(3000.0, 200.0), base)
    assert row == "| occupancy | 12+24 | 900 | 3000 (3.00x) | 0.50 (8.0x faster) | 200 MiB (0.25x) | 27.12 dB | 0.900 |"


def test_a_row_without_test_scores_leaves_render_and_scores_blank():
    """--no_test: no render time or test score to report, and no error for their absence (there was one)."""
    row = bench.report_row("variant", result(500.0, 400.0, tested=False), result(1000.0, 800.0, tested=False))
    assert row == "| variant | 12+24 | 900 | 500 (0.50x) | - | 400 MiB (0.50x) | - | - |"

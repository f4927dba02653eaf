"""Printable patches come out at the physical size asked for."""

import numpy as np
import pytest
from PIL import Image

from vlarmor.errors import VlarmorError
from vlarmor.report.printing import cm_to_px, export_patch, printable


def test_patch_is_printed_at_its_physical_size(tmp_path):
    tex = np.random.default_rng(0).uniform(0, 1, (16, 16, 3))
    out = export_patch(tex, 5.0, tmp_path / "p.png", dpi=300)
    img = Image.open(out)
    assert tuple(round(v) for v in img.info["dpi"]) == (300, 300)
    arr = np.asarray(img)
    margin, side = cm_to_px(1.0, 300), cm_to_px(5.0, 300)
    assert side == 591
    # the patch block starts after the margin and spans exactly `side` pixels
    block = arr[margin : margin + side, margin : margin + side]
    expected = np.asarray(Image.fromarray(np.round(tex * 255).astype(np.uint8)).resize(
        (side, side), Image.NEAREST))
    assert np.array_equal(block, expected)
    assert (arr[:margin] == 255).all()


def test_cli_export_from_png_and_safetensors(tmp_path):
    from safetensors.numpy import save_file

    from vlarmor.cli import main

    png = tmp_path / "patch.png"
    Image.fromarray(np.full((8, 8, 3), 128, np.uint8)).save(png)
    assert main(["export-patch", str(png), "--size-cm", "8", "--out", str(tmp_path / "a.png")]) == 0
    st = tmp_path / "patch.safetensors"
    save_file({"patch": np.full((3, 8, 8), 0.5, np.float32)}, str(st))
    assert main(["export-patch", str(st), "--size-cm", "15", "--dpi", "150",
                 "--out", str(tmp_path / "b.pdf")]) == 0
    assert main(["export-patch", str(tmp_path / "none.png"), "--size-cm", "5",
                 "--out", str(tmp_path / "c.png")]) == 2


def test_pdf_export(tmp_path):
    out = export_patch(np.zeros((4, 4, 3)), 20.0, tmp_path / "p.pdf", dpi=100)
    assert out.read_bytes().startswith(b"%PDF")


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"size_cm": 0.1}, "print size"), ({"dpi": 5}, "dpi"),
])
def test_bad_print_settings(kwargs, match):
    with pytest.raises(VlarmorError, match=match):
        printable(np.zeros((4, 4, 3)), **{"size_cm": 5.0, "dpi": 300, **kwargs})

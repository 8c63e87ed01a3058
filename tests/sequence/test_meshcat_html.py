"""The self-contained Meshcat HTML opens in headless Chromium, and the robot is in the picture.

Chromium is Debian's `chromium-headless-shell` (`make setup` installs it). The screenshot of
the recording is compared with one of the same page with the robot's geometry deleted: the
robot must account for a visible share of the pixels.
"""

import shutil
import subprocess

import numpy as np
from PIL import Image
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator

from n2m_drake.scenario import load_scenario
from n2m_drake.station import ARM_INSTANCE, BASE_INSTANCE, build_station

CHROMIUM = "chromium-headless-shell"


def screenshot(html_path, png_path):
    subprocess.run(
        [shutil.which(CHROMIUM) or CHROMIUM, "--no-sandbox", "--disable-gpu",
         "--enable-unsafe-swiftshader", "--window-size=480,360",
         "--virtual-time-budget=8000", f"--screenshot={png_path}", f"file://{html_path}"],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    return np.asarray(Image.open(png_path).convert("RGB"), dtype=np.int16)


def test_meshcat_html_shows_the_robot_in_headless_chromium(tmp_path):
    assert shutil.which(CHROMIUM), f"{CHROMIUM} missing: `make setup` installs it"
    scenario = load_scenario(filename="diagrams/pick.yaml", data="{head_camera: {fps: 0}}")
    meshcat = Meshcat()
    station = build_station(scenario, meshcat=meshcat)
    simulator = Simulator(station.diagram)
    station.visualizer.StartRecording(False)
    simulator.AdvanceTo(0.05)
    station.visualizer.StopRecording()
    station.visualizer.PublishRecording()
    meshcat.SetCameraPose([-2.0, -2.0, 2.0], [0.0, 0.0, 0.6])
    with_robot = tmp_path / "robot.html"
    with_robot.write_text(meshcat.StaticHtml())
    for instance in (BASE_INSTANCE, ARM_INSTANCE):
        meshcat.Delete(f"visualizer/{instance}")
    without_robot = tmp_path / "no_robot.html"
    without_robot.write_text(meshcat.StaticHtml())
    image = screenshot(with_robot, tmp_path / "robot.png")
    empty = screenshot(without_robot, tmp_path / "no_robot.png")
    assert image.shape == (360, 480, 3)
    changed = np.abs(image - empty).max(axis=2) > 30
    # The base and the arm cover a few percent of the view (~3 % here); the rest is the same.
    assert 0.01 < changed.mean() < 0.3
    rows, cols = np.nonzero(changed)
    assert rows.min() > 60 and cols.max() - cols.min() > 30  # a solid blob below the controls

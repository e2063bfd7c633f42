"""Compiles a mesh-free MuJoCo model of the FR3 for franka-sim, offline.

franka-sim's default model (MuJoCo Menagerie fr3v2) is downloaded from GitHub at start-up; CI
has no internet. The package ships franka_sim/models/fr3.urdf (the arm's kinematics and
inertias), so this strips its meshes and adds what the Menagerie model carries on top of the
URDF: rotor armature (without it the distal joints are light enough for the simulator's explicit
1 kHz servo to ring) and viscous joint damping. Usage: python build_mjcf.py OUT.xml
"""

import pathlib
import sys
import xml.etree.ElementTree as ET

import franka_sim
import mujoco

ARMATURE = 0.1  # kg m^2, the Menagerie FR3 value (franka_sim's mobile duo uses the same)
DAMPING = 1.0  # N m s / rad, the Menagerie franka_fr3 default class


def main(out: str) -> None:
    urdf = pathlib.Path(franka_sim.__file__).parent / "models" / "fr3.urdf"
    root = ET.parse(urdf).getroot()
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for e in list(link.findall(tag)):
                link.remove(e)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(
        mj,
        "compiler",
        {"discardvisual": "true", "fusestatic": "false", "balanceinertia": "true"},
    )
    spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    arm = [j for j in spec.joints if j.name.rsplit("joint", 1)[-1].isdigit()]
    if len(arm) != 7:
        sys.exit(f"{urdf}: expected 7 arm joints, found {[j.name for j in spec.joints]}")
    for j in arm:
        j.armature = ARMATURE
        j.damping = DAMPING
    spec.compile()
    tmp = pathlib.Path(out + ".tmp")
    tmp.write_text(spec.to_xml())
    tmp.replace(out)
    print(f"{out}: {len(arm)} joints ({', '.join(j.name for j in arm)})")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])

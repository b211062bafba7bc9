"""interfaces/uwbledger_msgs: a ROS 2 interface package whose .msg files are the definitions uwbledger uses."""

from __future__ import annotations

import json
import re
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

from uwbledger.ros2 import msgs

PKG = Path(__file__).resolve().parents[2] / "interfaces" / "uwbledger_msgs"
#: ROS 2's own .msg parser (Debian's python3-rosidl, installed by scripts/install-test-packages)
ROSIDL_PY = "/usr/bin/python3"


def _own_types() -> list[str]:
    return sorted(t for t in msgs.typestore().types if t.startswith("uwbledger_msgs/"))


def test_every_own_message_has_a_byte_identical_msg_file():
    assert _own_types() == [msgs.ROLES_TYPE]
    files = sorted(p.stem for p in (PKG / "msg").glob("*.msg"))
    assert files == [t.rsplit("/", 1)[1] for t in _own_types()]
    assert (PKG / "msg" / "Roles.msg").read_text() == msgs.ROLES_MSG


def test_package_xml_and_cmakelists_make_an_interface_package():
    root = ET.parse(PKG / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "uwbledger_msgs" == PKG.name
    assert {e.text for e in root.findall("buildtool_depend")} == {"ament_cmake", "rosidl_default_generators"}
    assert {e.text for e in root.findall("depend")} == {"std_msgs"}
    assert root.findtext("exec_depend") == "rosidl_default_runtime"
    assert root.findtext("member_of_group") == "rosidl_interface_packages"
    assert root.find("export").findtext("build_type") == "ament_cmake"
    cm = (PKG / "CMakeLists.txt").read_text()
    assert re.search(r"project\(uwbledger_msgs\)", cm)
    gen = re.search(r"rosidl_generate_interfaces\(\$\{PROJECT_NAME\}(.*?)\)", cm, re.S).group(1)
    listed = re.findall(r'"(msg/[^"]+\.msg)"', gen)
    assert sorted(listed) == sorted(f"msg/{p.name}" for p in (PKG / "msg").glob("*.msg"))
    assert "DEPENDENCIES std_msgs" in gen


def test_ros2s_own_parser_reads_the_same_fields_rosbags_registers():
    script = ("import json,sys\nfrom rosidl_adapter.parser import parse_message_file\n"
              "m = parse_message_file('uwbledger_msgs', sys.argv[1])\n"
              "print(json.dumps({'fields': [[str(f.type), f.name] for f in m.fields],"
              " 'constants': [[c.type, c.name, c.value] for c in m.constants]}))\n")
    res = subprocess.run([ROSIDL_PY, "-c", script, str(PKG / "msg" / "Roles.msg")], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert got["constants"] == [["uint8", "ROLE_PASSIVE", msgs.ROLE_PASSIVE], ["uint8", "ROLE_ACTIVE", msgs.ROLE_ACTIVE]]
    assert got["fields"] == [["std_msgs/Header", "header"], ["uint32", "tick"], ["uint16[]", "node_ids"],
                             ["uint8[]", "roles"], ["float64", "cost"], ["string", "source"], ["string", "ledger_tx"]]
    # and rosbags (which the DDS bridge and the exports use) registered the same field names in the same order
    roles_cls = msgs.typestore().types[msgs.ROLES_TYPE]
    fields = [f for f in roles_cls.__dataclass_fields__ if not f.isupper() and f != "__msgtype__"]
    assert fields == [n for _, n in got["fields"]]
    assert roles_cls.ROLE_ACTIVE == msgs.ROLE_ACTIVE and roles_cls.ROLE_PASSIVE == msgs.ROLE_PASSIVE

"""The Foxglove layout we ship (``docs/foxglove/stringpose-layout.json``), built with ``foxglove.layouts``.

A 3D panel (fixed frame ``ring``: the ring, the helmet following its transform, the strings, the pose axis), plots of
the position (mm) and the Euler angles (deg) from the ``sample`` channel, the core's status and the latest sample's
quality as raw messages. Topics are those of ``stringpose foxglove`` and of the MCAP export for rig ``rig``.

    python -m stringpose.bridges.foxglove_layout [RIG] > docs/foxglove/stringpose-layout.json
"""

from __future__ import annotations

import json
import sys

import foxglove.layouts as fl


def layout(rig: str = "rig1") -> fl.Layout:
    p = f"/stringpose/{rig}"
    three_d = fl.ThreeDeePanel(
        title="rig",
        config=fl.ThreeDeeConfig(
            fixed_frame="ring",
            follow_tf="ring",
            follow_mode="follow-none",
            topics={
                f"{p}/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                f"{p}/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.05),
                f"{p}/foxglove/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.05),
            },
        ),
    )
    pos = fl.PlotPanel(title="position (mm)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{p}/sample.pos_mm[{i}]", label=f"{a}_mm") for i, a in enumerate("xyz")]))  # fmt: skip
    angles = ("a_z", "a_y", "a_x")
    rot = fl.PlotPanel(title="ZYX Euler angles (deg)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{p}/sample.euler_zyx_deg[{i}]", label=a) for i, a in enumerate(angles)]))  # fmt: skip
    status = fl.RawMessagesPanel(title="core status", config=fl.RawMessagesConfig(topic_path=f"{p}/status"))
    quality = fl.RawMessagesPanel(title="sample quality", config=fl.RawMessagesConfig(topic_path=f"{p}/sample"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=pos), fl.SplitItem(proportion=1, content=rot),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(proportion=1, content=quality), fl.SplitItem(proportion=1, content=status)]))])  # fmt: skip
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))  # fmt: skip


def layout_json(rig: str = "rig1") -> str:
    """The layout as indented JSON (what the shipped file holds)."""
    return json.dumps(json.loads(layout(rig).to_json()), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_json(sys.argv[1] if len(sys.argv) > 1 else "rig1"))

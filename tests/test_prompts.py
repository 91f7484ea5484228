"""Prompt rendering (paper appendix B): layouts, views, variants, ablations, direct output."""

import pytest

from llavida_core.answer import parse_answer
from llavida_core.prompts import (
    CAMERA_ORDER,
    Ablations,
    PromptOptions,
    answer_text,
    constant_prefix,
    conversation,
    ego_text,
    history_cm_steps,
    perception_text,
    prediction_text,
    user_message,
)

# The appendix's human_message_value, word for word (with {ego} and {perception} left to fill).
PAPER_HUMAN = (
    "You are provided with six synchronized camera images captured from the ego-vehicle "
    "in the following order: rear, rear-left, rear-right, front, front-left, and front-right. "
    "The current state information of the ego-vehicle is: {ego}. "
    "The current perceived notable objects are listed here: {perception}. "
    "<task> First, formulate a concise context that integrates scene perception and short-term motion prediction. "
    "You should provide approximate 2-D Bird-Eye-View coordinates for every notable object's future waypoints in 3 seconds "
    "in your reasoning process. The higher the ego velocity is, the more distant objects you should consider. "
    "Then, based on perception and prediction, provide your chain-of-thought reasoning about the current driving scene, "
    "integrating potential effects of the notable objects, road and contextual factors, semantic grounding, "
    "and the driver's mental picture. "
    "After that, derive an appropriate driving decision sequence for 3 seconds ahead (one decision per second) and return it exactly "
    "as a list of lists in the format [['<LATERAL>', '<LONGITUDINAL>'], ['<LATERAL>', '<LONGITUDINAL>'], ['<LATERAL>', '<LONGITUDINAL>']]. "
    "Finally, based on all context and the derived driving decisions, plan a safe, feasible 3-second trajectory of 6 waypoints and return it exactly "
    "as a list of waypoint tuples in the format [(x1,y1), (x2,y2), (x3,y3), (x4,y4), (x5,y5), (x6,y6)] "
    "(one waypoint per 0.5 s). </task> "
    "<meta action pool> Permissible lateral actions: VEER_LEFT | VEER_RIGHT | CHANGE_LANE_LEFT | CHANGE_LANE_RIGHT | STRAIGHT | TURN_LEFT | TURN_RIGHT. "
    "Permissible longitudinal actions: ACCELERATE | MAINTAIN | DECELERATE | BRAKE_TO_STOP. </meta action pool> "
    "<coordinate instruction> Coordinates: X-axis is lateral (left/right), Y-axis is longitudinal (forward). "
    "You are at (0,0). Units: meters. </coordinate instruction>"
)


def make_record(speed=5.123, objects=None, direct=False):
    objs = objects if objects is not None else [
        {"track_id": "a", "category": "vehicle.car", "cls": "car", "position": [3.204, 30.0], "velocity": [0.0, -2.0],
         "yaw": 0.0, "size": [1.9, 4.5, 1.6], "history": [[3.2, 34.0], [3.2, 33.0], [3.2, 32.0], [3.2, 31.0]],
         "history_mask": [0.0, 1.0, 1.0, 1.0],
         "future": [[3.2, 29.0], [3.2, 28.0], [3.1, 27.0], [3.1, 26.0], [0.0, 0.0], [0.0, 0.0]],
         "future_mask": [1.0, 1.0, 1.0, 1.0, 0.0, 0.0]},
        {"track_id": "b", "category": "human.pedestrian.adult", "cls": "pedestrian", "position": [-1.5, -20.0],
         "velocity": [-0.004, 0.0], "yaw": 0.0, "size": [0.6, 0.7, 1.8], "history": [[0, 0]] * 4,
         "history_mask": [0.0] * 4, "future": [[-1.5, -20.0]] * 6, "future_mask": [1.0] * 6}]
    return {
        "sample_token": "tok", "ego": {"speed_mps": speed, "acceleration_mps2": -0.5, "yaw_rate_radps": 0.01,
                                       "heading_global_rad": 1.0, "mission_goal": "LEFT"},
        "ego_history": [[0.0, 0.0], [0.01, -7.5], [0.0, -5.0], [0.0, -2.5]], "ego_history_mask": [0.0, 1.0, 1.0, 1.0],
        "ego_future": [[0.0, 2.5], [0.1, 5.0], [0.3, 7.5], [0.6, 10.0], [1.0, 12.5], [1.5, 15.0]],
        "ego_future_mask": [[1.0, 1.0]] * 6,
        "meta_actions": [["STRAIGHT", "MAINTAIN"], ["VEER_LEFT", "MAINTAIN"], ["TURN_LEFT", "DECELERATE"]],
        "objects": objs,
        "reasoning": {"prediction": prediction_text(objs), "text": "1) Potential effects\n   none", "accepted": True},
        "direct": direct,
    }


def test_paper_verbatim_is_the_appendix_text():
    rec = make_record()
    msg = user_message(rec, PromptOptions(variant="paper_verbatim"))
    assert [i["type"] for i in msg["content"]] == ["image"] * 6 + ["text"]
    assert [i["view"] for i in msg["content"][:6]] == list(CAMERA_ORDER)
    assert CAMERA_ORDER == ("CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_FRONT", "CAM_FRONT_LEFT",
                            "CAM_FRONT_RIGHT")
    expected = PAPER_HUMAN.format(ego=ego_text(rec), perception=perception_text(rec["objects"]))
    assert msg["content"][-1]["text"] == expected


def test_default_variant_states_our_sign():
    text = user_message(make_record(), PromptOptions())["content"][-1]["text"]
    assert "positive to the right" in text
    assert text.replace("(positive to the right, negative to the left)", "(left/right)").replace(
        "longitudinal (positive forward)", "longitudinal (forward)") == PAPER_HUMAN.format(
        ego=ego_text(make_record()), perception=perception_text(make_record()["objects"]))


def test_ego_and_perception_strings():
    rec = make_record()
    ego = ego_text(rec)
    assert ego.startswith("speed 5.12 m/s, acceleration -0.50 m/s^2, yaw rate 0.01 rad/s")
    assert "[(0.01, -7.50), (0.00, -5.00), (0.00, -2.50)]" in ego  # the masked -2.0 s point is left out
    assert ego.endswith("mission goal: turn left")
    per = perception_text(rec["objects"])
    assert per == ("car at (3.20, 30.00) with velocity (0.00, -2.00) m/s; "
                   "pedestrian at (-1.50, -20.00) with velocity (0.00, 0.00) m/s")
    assert "past positions [(3.20, 33.00)" in perception_text(rec["objects"], object_history=True)
    assert perception_text([]) == "none"
    pred = prediction_text(rec["objects"])
    assert "car at (3.20, 30.00): future waypoints [(3.20, 29.00), (3.20, 28.00), (3.10, 27.00), (3.10, 26.00)]" in pred
    assert "3-second trajectory" not in pred


def test_front_view_changes_camera_sentence_and_images():
    msg = user_message(make_record(), PromptOptions(views="front"))
    assert [i.get("view") for i in msg["content"] if i["type"] == "image"] == ["CAM_FRONT"]
    assert msg["content"][-1]["text"].startswith("You are provided with one camera image captured from the "
                                                 "ego-vehicle's front camera.")


def test_schema_first_constant_prefix_is_byte_identical():
    opts = PromptOptions(layout="schema_first")
    a = user_message(make_record(speed=1.0), opts)
    b = user_message(make_record(speed=9.0, objects=[]), opts)
    assert a["content"][0] == b["content"][0]
    assert a["content"][0]["text"] == constant_prefix(opts)
    assert [i["type"] for i in a["content"]] == ["text"] + ["image"] * 6 + ["text"]
    assert a["content"][-1] != b["content"][-1]
    assert a["content"][-1]["text"].startswith("The current state information of the ego-vehicle is: speed 1.00")
    assert "<task>" not in a["content"][-1]["text"]


def test_answer_canonical_and_direct_parse():
    rec = make_record()
    full = answer_text(rec, PromptOptions())
    assert full.startswith("<prediction> car at (3.20, 30.00)")
    assert "<think> 1) Potential effects" in full
    parsed = parse_answer(full)
    assert parsed.ok and parsed.meta_actions == [tuple(a) for a in rec["meta_actions"]]
    assert parsed.trajectory.tolist() == rec["ego_future"]
    direct = answer_text(rec, PromptOptions(), direct=True)
    assert direct.startswith("### Correct action:")
    assert parse_answer(direct).ok
    conv = conversation(make_record(direct=True), PromptOptions())
    assert conv[1]["role"] == "assistant" and conv[1]["content"][0]["text"] == direct


def test_compact_answer_format_is_opt_in_and_parses_to_the_same_labels():
    rec = make_record(direct=True)
    compact = answer_text(rec, PromptOptions(answer_format="compact"))
    assert compact.startswith("### traj-cm: ") and "3-second trajectory" not in compact
    parsed = parse_answer(compact)
    assert parsed.format == "compact" and parsed.trajectory.tolist() == rec["ego_future"]
    assert parsed.meta_actions == [tuple(a) for a in rec["meta_actions"]]
    assert PromptOptions().answer_format == "canonical"
    # the meta-action ablation: the six steps alone, still parsed, no actions
    bare = answer_text(rec, PromptOptions(answer_format="compact", ablations=Ablations(meta_action=False)))
    assert bare == "### traj-cm: " + compact.split(";", 1)[1]
    parsed = parse_answer(bare)
    assert parsed.ok and parsed.meta_actions is None and parsed.trajectory.tolist() == rec["ego_future"]


def test_cm_steps_history_is_opt_in_and_sums_back_to_the_waypoints():
    import numpy as np

    from llavida_core.answer import format_compact

    rec = make_record(direct=True)
    assert "history waypoints [(" in ego_text(rec)  # the paper's form stays the default
    assert PromptOptions().history_format == "waypoints"
    text = user_message(rec, PromptOptions(history_format="cm_steps"))["content"][-1]["text"]
    steps = history_cm_steps(rec["ego_history"], rec["ego_history_mask"])
    assert f"2-second history in cm steps per 0.5 s {steps}, mission goal" in text and "waypoints [(" not in text
    cm = np.array([[int(v) for v in s.split(",")] for s in steps.split(";")])
    valid = np.asarray(rec["ego_history_mask"], dtype=float).reshape(len(rec["ego_history"]), -1)[:, 0] > 0
    hist_cm = np.rint(np.asarray(rec["ego_history"])[valid] * 100)
    # the steps walk from the oldest valid waypoint to the ego at (0, 0)
    assert np.array_equal(hist_cm[0] + cm.sum(axis=0), [0, 0])
    # a constant-velocity history reads like the compact answer's steps
    hist = [[0.0, -18.0], [0.0, -13.5], [0.0, -9.0], [0.0, -4.5]]
    assert history_cm_steps(hist, [1, 1, 1, 1]) == "0,450;0,450;0,450;0,450"
    assert format_compact([[0.0, 4.5 * k] for k in range(1, 7)], [["STRAIGHT", "MAINTAIN"]] * 3).endswith(
        ";" + ";".join(["0,450"] * 6))
    # masked waypoints: no step across a gap, "none" without any history
    assert history_cm_steps(hist, [1, 1, 0, 1]) == "0,450;0,450"
    assert history_cm_steps(hist, [0, 0, 0, 0]) == "none"


@pytest.mark.parametrize("switch,absent_prompt,absent_answer", [
    ("motion", "future waypoints in 3 seconds", "<prediction>"),
    ("reasoning", "chain-of-thought", "<think>"),
    ("meta_action", "<meta action pool>", "### Correct action:"),
])
def test_label_ablations(switch, absent_prompt, absent_answer):
    opts = PromptOptions(ablations=Ablations(**{switch: False}))
    rec = make_record()
    assert absent_prompt not in user_message(rec, opts)["content"][-1]["text"]
    ans = answer_text(rec, opts)
    assert absent_answer not in ans
    assert parse_answer(ans).ok


def test_input_ablations():
    rec = make_record()
    text = user_message(rec, PromptOptions(ablations=Ablations(ego=False)))["content"][-1]["text"]
    assert "state information of the ego-vehicle" not in text and "notable objects are listed" in text
    text = user_message(rec, PromptOptions(ablations=Ablations(objects=False)))["content"][-1]["text"]
    assert "notable objects are listed" not in text and "state information of the ego-vehicle" in text
    msg = user_message(rec, PromptOptions(layout="schema_first", ablations=Ablations(ego=False, objects=False)))
    assert msg["content"][-1]["type"] == "image"  # no per-sample text at all


def test_brief_instruction_is_opt_in_short_and_names_the_answer_grammar():
    rec = make_record(direct=True)
    paper = PromptOptions(layout="schema_first", views="front", answer_format="compact")
    brief = paper.model_copy(update={"instruction": "brief"})
    assert PromptOptions().instruction == "paper" and "<meta action pool>" in constant_prefix(paper)
    head = constant_prefix(brief)
    assert len(head) < len(constant_prefix(paper)) / 4
    assert "### traj-cm:" in head and "3 action codes" in head and "x right" in head
    assert "<meta action pool>" not in head and "camera" in head.lower()
    # the per-sample part is the paper's; the brief text is the constant part of every schema_first turn
    msg = user_message(rec, brief)["content"]
    assert msg[0]["text"] == head and msg[-1]["text"] == user_message(rec, paper)["content"][-1]["text"]
    # the text follows the answer format and the meta-action ablation
    no_meta = brief.model_copy(update={"ablations": Ablations(meta_action=False)})
    assert "action codes" not in constant_prefix(no_meta) and "### traj-cm:" in constant_prefix(no_meta)
    canonical = brief.model_copy(update={"answer_format": "canonical"})
    assert "### 3-second trajectory:" in constant_prefix(canonical) and "### Correct action:" in constant_prefix(canonical)
    six = canonical.model_copy(update={"views": "all", "layout": "paper"})
    text = user_message(rec, six)["content"][-1]["text"]
    assert text.startswith("Six camera images: rear, rear-left") and text.endswith("you at (0,0).")


def test_system_layout_puts_the_constant_text_in_a_system_turn():
    from llavida_core.prompts import prompt_messages

    rec = make_record(direct=True)
    schema = PromptOptions(layout="schema_first", views="front")
    system = schema.model_copy(update={"layout": "system"})
    conv = conversation(rec, system)
    assert [m["role"] for m in conv] == ["system", "user", "assistant"]
    assert conv[0]["content"] == [{"type": "text", "text": constant_prefix(system)}]
    assert [c["type"] for c in conv[1]["content"]] == ["image", "text"]
    assert conv[1]["content"][-1] == user_message(rec, schema)["content"][-1]  # the per-sample text
    assert conv[2] == conversation(rec, schema)[1]
    assert prompt_messages(rec, system) == conv[:2] and prompt_messages(rec, schema) == [user_message(rec, schema)]
    both_out = system.model_copy(update={"ablations": Ablations(ego=False, objects=False)})
    assert [c["type"] for c in user_message(rec, both_out)["content"]] == ["image"]


def test_cm_fixed_history_is_written_last_in_the_answers_own_notation():
    rec = make_record(direct=True)
    options = PromptOptions(layout="schema_first", answer_format="cm_fixed", history_format="cm_fixed",
                            instruction="brief")
    text = user_message(rec, options)["content"][-1]["text"]
    steps = history_cm_steps(rec["ego_history"], rec["ego_history_mask"], fixed=True)
    # the objects come first, the ego state last, and the history ends the turn
    assert text.index("notable objects") < text.index("state information")
    speed_cm = round(rec["ego"]["speed_mps"] * 50)
    assert text.endswith(f"2-second history in cm steps per 0.5 s {steps}, velocity in cm per 0.5 s:+000,+{speed_cm:03d}.")
    assert all(len(s) == 9 and s[0] in "+-" and s[5] in "+-" for s in steps.split(";"))
    # a constant-velocity plan repeats the history's last step
    hist = [[0.0, -18.0], [0.0, -13.5], [0.0, -9.0], [0.0, -4.5]]
    assert history_cm_steps(hist, [1, 1, 1, 1], fixed=True) == ";".join(["+000,+450"] * 4)
    answer = answer_text({**rec, "ego_future": [[0.0, 4.5 * k] for k in range(1, 7)]}, options)
    assert answer.startswith("### traj-cm:" + ";".join(["+000,+450"] * 6) + ";")
    assert parse_answer(answer).format == "cm_fixed"
    # the other formats keep the paper's order: ego first
    other = user_message(rec, PromptOptions(history_format="cm_steps"))["content"][-1]["text"]
    assert other.index("state information") < other.index("notable objects")


@pytest.mark.parametrize("backbone", ["qwen25vl", "internvl"])
def test_cm_fixed_puts_the_first_answer_step_a_fixed_number_of_tokens_after_the_velocity(backbone):
    """The copy distance must not depend on the signs or values (BPEs merge " -" but not " +").

    Qwen2's pre-tokenizer makes every digit a token. LLaMA-3's groups up to three digits, which the real
    vocabulary holds as one token each but the tiny preset's small BPE does not, so LLaVA-NeXT is left out.
    """
    from llavida_core.plugins import load_registry

    tokenizer = load_registry().backbone(backbone).build_tokenizer("test")
    options = PromptOptions(layout="schema_first", answer_format="cm_fixed", history_format="cm_fixed",
                            instruction="brief")
    distances = set()
    for speed, first in ((9.06, [0.05, 4.53]), (3.1, [-0.62, 1.5]), (12.4, [1.31, 6.2]), (0.0, [0.0, 0.0])):
        rec = make_record(direct=True)
        rec["ego"] = {**rec["ego"], "speed_mps": speed}
        rec["ego_future"] = [[first[0] * k, first[1] * k] for k in range(1, 7)]
        prompt = user_message(rec, options)["content"][-1]["text"]
        answer = answer_text(rec, options)
        ids = tokenizer(prompt + "<end of turn>" + answer, add_special_tokens=False)["input_ids"]
        velocity = tokenizer(prompt[:prompt.rindex(":") + 1], add_special_tokens=False)["input_ids"]
        header = tokenizer(prompt + "<end of turn>" + answer[:answer.index(":") + 1],
                           add_special_tokens=False)["input_ids"]
        assert ids[:len(velocity)] == velocity and ids[:len(header)] == header
        distances.add(len(header) - len(velocity))
    assert len(distances) == 1

"""Every prompt of the paper, verbatim, as ``str.format`` templates.

Text in the paper's colour (the trajectory-dependent parts) is a ``{field}``; everything else is
copied from the paper's appendix. Where the paper prints no text for a prompt we need (the two
auxiliary training tasks of App. A.2), the template is ours and says so.
"""

from __future__ import annotations

# App. A.1, 'Gemini Prompt'. The doubled braces are the paper's own: the template is formatted once,
# which leaves single braces in the example, exactly as Gemini saw it.
ANNOTATOR_PROMPT = (
    "Attached are images of a robot performing a task, and the real actions in a text file called "
    "trajectory_log_content.\n"
    "You are programming a 4-DoF robot arm (x,y,z,gripper). Positive x points forward (negative x points "
    "backward) with respect robot's end-effector. Positive y points left (negative y points right) with "
    "respect to the robot's end effector. Positive z points up (negative z points down) with respect to the "
    "robot's end-effector. The gripper takes a binary value of 1 for open and 0 for closed.\n\n"
    "Your task is to analyze the language instruction found in the trajectory log. Crucially, first think "
    "step-by-step and explain your reasoning for each action phase necessary to complete the instruction "
    "given all the images and their ordering during the trajectory. Be short and concise. Output your "
    "reasoning as a structured JSON file.\n\n"
    "Then, after you've explained your reasoning, give the actions with respect to (dx, dy, dz, gripper) that "
    "the robot must execute to achieve this goal given the orientation described previously, associating each "
    "action or group of actions with the natural language decomposition you decided on. Store these actions in "
    "JSON format as a list of dictionaries, where each dictionary has 'step_description' (string) and "
    "'actions' (list of lists representing [dx, dy, dz, gripper]). Make sure your actions match what is "
    "provided in the attached .txt file.\n"
    "For example:\n"
    "{{\n"
    '"step_description": "Grasp the Pepper",\n'
    '"actions": [\n'
    "      [0.010, 0.026, 0.002, 1.0],\n"
    "      [0.017, 0.033, 0.008, 1.0],\n"
    "      [0.003, 0.007, -0.018, 1.0],\n"
    "      [-0.006, 0.0, -0.015, 1.0],\n"
    "      [0.003, 0.002, 0.001, 0.0]\n"
    "    ]\n"
    "}}\n"
    "Here is the trajectory log content:\n"
    "{trajectory_log_content}\n"
)

# App. A.2, 'Human Prompt' of the training data. The paper's coloured part is 'image (obs_0.jpg)'.
TRAINING_ACTION_PROMPT = (
    "You are programming a 4-DoF robot arm. Based on the {image} and subtask '{subtask}', output the "
    "sequence of low-level [x, y, z, gripper] actions needed to accomplish the task."
)

# App. C.4, 'Subtask Prediction Prompt'.
SUBTASK_PROMPT = (
    "Describe the sequence of remaining high-level steps required to complete the overall task '{task}', "
    "starting from the current state. Give your output as a list. Be specific and do not skip steps. Here is "
    "an example for 'put the pot in the sink': ['Move Down to Pot', 'Grasp Pot', 'Lift Pot High', "
    "'Move Pot Left to the Sink', 'Lower Pot to Sink', 'Release']. Start with 'Move to'"
)

# App. C.4, 'Motion-Planning Prompt'.
MOTION_PLANNING_PROMPT = (
    "Given the image, reason about what high-level actions the robot arm should take to complete the task "
    '"{subtask}". +dx is forward, -dx is backward, +dy is left, -dy is right, +dz is up, -dz is down, 1 is '
    "gripper open, 0 is gripper closed. Provide concise, accurate spatial reasoning."
)

# App. C.4, 'Action Generation Prompt'.
ACTION_GENERATION_PROMPT = (
    "You are programming a 4-DoF robot arm (x,y,z,gripper). +dx is forward, -dx is backward, +dy is left, "
    "-dy is right, +dz is up, -dz is down, 1 is gripper open, 0 is gripper closed. Based on the sub-task "
    "'{subtask}' and the reasoning '{reasoning}', output the sequence of low-level [dx, dy, dz, gripper] "
    "actions needed as a python list of lists. Be concise in direction of movement. Example format: "
    "[[dx1,dy1,dz1, grip1], [dx2,dy2,dz2, grip2]]. PROVIDE ONLY THE PYTHON LIST."
)

# App. C.5, 'Verifier Instructions'. The coloured parts name the inputs; we keep the paper's words.
VERIFIER_INSTRUCTIONS = (
    "You are a precision-oriented robot inspector. Your primary job is to evaluate the two images "
    "({before}, {after}) if the 'Current Subtask' ({current}) was executed with enough precision to "
    "guarantee the success of the 'Next Subtask' ({next}).\n\n"
    "CRITICAL RULE: Judge the Precondition.\n\n"
    "A 'move to' action is ONLY successful if the final position is perfectly aligned for the subsequent "
    "action, i.e., executing a grasp as the next step will result in a successful grasp. A 'close enough' "
    "position is a FAILURE if it jeopardizes the next step.\n\n"
    "For a 'grasp' subtask to succeed, the gripper MUST be centered directly above the object's grasp point "
    "in the preceding 'move' step. Any significant offset or misalignment in the 'after' image is a failure.\n\n"
    "Provide your analysis in the specified JSON format, following the turn-based examples."
)

# App. C.5, 'Expected Model Output (JSON)'.
VERIFIER_OUTPUT_EXAMPLE = (
    "{\n"
    '  "success": true,\n'
    '  "confidence": "High",\n'
    '  "reasoning": "This is a successful grasp because the second image clearly shows the robot has '
    'successfully grasped the eggplant."\n'
    "}"
)

# Ours: App. A.2 describes the subtask-completion data (o_i, o_j, l_i) but prints no prompt.
SUBTASK_COMPLETION_PROMPT = (
    "The first image was taken before and the second image after the robot arm worked on the subtask "
    "'{subtask}'. Was the subtask completed successfully? Answer yes or no."
)

# Ours: App. A.2 describes the direction data (threshold 2.5 cm) but prints no prompt.
DIRECTION_PROMPT = (
    "To complete the subtask '{subtask}', which direction should the robot arm move along the {axis} axis? "
    "+d{axis} is {positive}, -d{axis} is {negative}. Answer {positive}, {negative}, or none."
)

# Ours: the reactive (OpenVLA-style) baseline maps the instruction and the image straight to an
# action chunk; the wording follows App. A.2's training prompt with the instruction as the task.
REACTIVE_PROMPT = (
    "You are programming a 4-DoF robot arm. Based on the image and task '{instruction}', output the "
    "sequence of low-level [x, y, z, gripper] actions needed next."
)

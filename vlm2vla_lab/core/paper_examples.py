"""The paper's worked examples, transcribed verbatim (tests and notebooks check our code against them)."""

#: App. A.2, 'Original Sub-Trajectory Action Data' for the subtask 'Grasp the Yellow Pepper' (10 raw actions).
PEPPER_SUBTASK = "Grasp the Yellow Pepper"
PEPPER_RAW = [
    [0.000, 0.000, 0.000, 1.0],
    [-0.002, 0.000, -0.007, 1.0],
    [0.000, -0.004, -0.016, 1.0],
    [0.002, -0.002, -0.014, 1.0],
    [0.003, 0.000, -0.008, 1.0],
    [0.002, 0.000, -0.011, 1.0],
    [0.000, 0.000, -0.005, 1.0],
    [0.000, 0.000, -0.007, 1.0],
    [0.000, 0.000, -0.006, 1.0],
    [0.001, -0.003, -0.003, 0.0],
]

#: App. A.2, 'Post-Processed Sub-Trajectory Action Data' (the printed 4 actions, line breaks removed).
PEPPER_MERGED_TEXT = "[[-0.002, -0.004, -0.023, 1.0], [0.007, -0.002, -0.045, 1.0], [0.0, 0.0, -0.006, 1.0], [0.001, -0.003, -0.003, 0.0]]"

#: App. A.3, the same chunk 'Under Action Tokenization' with the Gemma-3 digit table.
PEPPER_TOKEN_TEXT = "[[-<unused6133>.<unused6133><unused6133><unused6135>, -<unused6133>.<unused6133><unused6133><unused6137>, -<unused6133>.<unused6133><unused6135><unused6136>, <unused6134>.<unused6133>], [<unused6133>.<unused6133><unused6133><unused6140>, -<unused6133>.<unused6133><unused6133><unused6135>, -<unused6133>.<unused6133><unused6137><unused6138>, <unused6134>.<unused6133>], [<unused6133>.<unused6133>, <unused6133>.<unused6133>, -<unused6133>.<unused6133><unused6133><unused6139>, <unused6134>.<unused6133>], [<unused6133>.<unused6133><unused6133><unused6134>, -<unused6133>.<unused6133><unused6133><unused6136>, -<unused6133>.<unused6133><unused6133><unused6136>, <unused6133>.<unused6133>]]"

#: App. A.1, 'Gemini Language Annotation Example' for L = 'open the silver pot': 6 steps, 29 actions,
#: exactly as printed (the paper wraps long strings across lines inside the JSON).
OPEN_POT_INSTRUCTION = "open the silver pot"
OPEN_POT_ANNOTATION = """\
[
  {
    "STEP_DESCRIPTION": "Move to Lid Handle",
    "REASONING": "The robot must first navigate its end-effector to be directly above
        the lid handle. This requires moving downwards (-dz) and adjusting the 
        horizontal position (likely backward -dx and right -dy based on the initial 
        position and target). The gripper must remain open (1) for grasping.",
    "MAIN_MOVEMENTS": "Primarily backward (-dx), right (-dy), and downward (-dz) 
        movements. Gripper remains open (1).",
    "ACTIONS": [
      [ 0.0,  0.0,  0.0,  1.0 ],
      [ -0.002,  -0.002,  -0.013,  1.0 ],
      [ -0.023,  -0.007,  -0.005,  1.0 ],
      [ -0.018,  -0.006,  0.022,  1.0 ],
      [ -0.018,  -0.005,  -0.003,  1.0 ],
      [ -0.018,  -0.006,  -0.005,  1.0 ],
      [ -0.015,  -0.014,  -0.014,  1.0 ],
      [ -0.004,  -0.010,  -0.007,  1.0 ],
      [ 0.0,  -0.005,  -0.003,  1.0 ]
    ]
  },
  {
    "STEP_DESCRIPTION": "Grasp Lid Handle",
    "REASONING": "Once positioned correctly, the robot needs to grasp the handle. 
        This involves closing the gripper (0). There might be a final small downward 
        adjustment (-dz) just before or during the grasp.",
    "MAIN_MOVEMENTS": "Close gripper (0), minor downward adjustment (-dz). 
        Gripper changes to 0.",
    "ACTIONS": [
      [ 0.002,  -0.007,  -0.010,  0.0 ]
    ]
  },
  {
    "STEP_DESCRIPTION": "Lift Lid",
    "REASONING": "After securing the handle, the robot must lift the lid vertically 
        (+dz) to clear the base of the pot. It also needs to move it slightly away 
        from the pot base, involving some horizontal movement (likely forward +dx 
        and left +dy). The gripper remains closed (0) to hold the lid.",
    "MAIN_MOVEMENTS": "Primarily upward (+dz), forward (+dx), and left (+dy). 
        Gripper remains closed (0).",
    "ACTIONS": [
      [ 0.007,  0.0,  -0.001,  0.0 ],
      [ 0.002,  0.0,  0.0,  0.0 ],
      [ -0.002,  -0.002,  0.0,  0.0 ],
      [ -0.004,  0.0,  0.002,  0.0 ],
      [ 0.0,  0.004,  0.004,  0.0 ],
      [ 0.015,  0.014,  0.017,  0.0 ],
      [ 0.023,  0.007,  0.020,  0.0 ]
    ]
  },
  {
    "STEP_DESCRIPTION": "Move Lid to Placement Spot & Lower",
    "REASONING": "The goal is to open the pot, implying the lid needs to be placed 
        somewhere else. This involves horizontal movement (forward +dx, left +dy) 
            towards the placement spot and then lowering the lid (-dz). The gripper 
            stays closed (0).",
    "MAIN_MOVEMENTS": "Primarily forward (+dx), left (+dy), and downward (-dz). 
        Gripper remains closed (0).",
    "ACTIONS": [
      [ 0.027,  0.008,  -0.003,  0.0 ],
      [ 0.021,  0.017,  -0.007,  0.0 ],
      [ 0.018,  0.007,  -0.011,  0.0 ],
      [ 0.015,  0.007,  -0.010,  0.0 ],
      [ 0.010,  0.004,  -0.014,  0.0 ]
    ]
  },
  {
    "STEP_DESCRIPTION": "Release Lid",
    "REASONING": "Once the lid is resting on the surface, the robot must release it 
        by opening the gripper (1).",
    "MAIN_MOVEMENTS": "Open gripper (1). Gripper changes to 1.",
    "ACTIONS": [
      [ 0.003,  0.001,  -0.002,  1.0 ]
    ]
  },
  {
    "STEP_DESCRIPTION": "Retract",
    "REASONING": "Finally, the robot should move its arm away from the lid and 
        the pot to a safe, neutral position, typically upwards (+dz) and potentially 
            backward (-dx). The gripper remains open (1).",
    "MAIN_MOVEMENTS": "Primarily upward (+dz) and backward (-dx). 
        Gripper remains open (1).",
    "ACTIONS": [
      [ -0.002,  -0.002,  0.0,  1.0 ],
      [ -0.005,  -0.005,  0.006,  1.0 ],
      [ 0.0,  -0.003,  0.022,  1.0 ],
      [ -0.010,  0.002,  0.022,  1.0 ],
      [ -0.010,  -0.001,  0.017,  1.0 ],
      [ 0.0,  0.0,  0.001,  1.0 ]
    ]
  }
]
"""

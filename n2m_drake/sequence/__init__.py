"""The navigate → perceive → predict → reposition → manipulate sequence (design §7).

``config`` holds the scenario's ``sequence`` section (light: the scenario imports it);
``sequencer`` the Sequencer LeafSystem and its plain-Python core; ``policy`` the stage policy
runner; ``builder`` ``build_sequence(scenario)``, which composes the station with one
predictor system per stage, the planner, the stages' policies and the sequencer; ``metrics``
per-trial records and the Sankey figure.
"""

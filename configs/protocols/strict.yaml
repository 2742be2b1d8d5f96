# sim.protocol: strict -- the executor that forgives nothing, for the planner's own mistakes: the
# hand opens only to the grasp width plus sim.open_margin (not fully) and a contact on the way
# in fails the trial (touching the table, or blocked by an object) instead of closing there.
# Scenes, camera and round rules are mrgpd's; applied over the defaults and under any --config
# file and --set, as every protocol preset.
sim:
  protocol: strict
  approach_contact: strict
  pregrasp_opening: width

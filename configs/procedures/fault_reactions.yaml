# The server's safety reactions to faults, each timed from the injection: a drive lost
# from the bus, an EMCY, an over-temperature and a brake that does not open. Every
# scenario starts arm 1's motors, releases the brakes, injects one fault and expects the
# recovery (brakes engaged, motors stopped) and the SAFETY_EVENT within a bound; the
# reaction time is in the report (details.reaction_s, the JUnit property). Simulator
# only (inject steps are refused against a real robot):
#   marmctl server --sim &   marmctl procedure run fault_reactions
# Format: docs/procedures.md.
name: fault_reactions
description: node lost, EMCY, over-temperature and a stuck brake -> recovery within bounds
period_ms: 4

steps:
  - connect
  - discover: {expect: robot}

  # 1. a drive of arm 2 drops off the bus: its heartbeat (100 ms) is missed
  - start_motors: {joints: [11, 12, 13, 14, 15, 16], mode: position}
  - release_brakes
  - name: drive 23 lost
    inject: {node: 23, fault: node_lost}
  - name: recovery after node 23 lost
    expect:
      safety_event: {cause: node_lost, node: 23}
      brakes: {joints: [11, 12, 13, 14, 15, 16], status: engaged}
      state: motors_stopped
      within_s: 0.5                     # heartbeat consumer time + the brakes
  - inject: {node: 23, fault: node_lost, clear: true}
  - wait: 0.3

  # 2. a drive reports an EMCY (0x5000 device hardware)
  - start_motors: {joints: [11, 12, 13, 14, 15, 16], mode: position}
  - release_brakes
  - name: EMCY of drive 12
    inject: {node: 12, fault: emcy, code: 0x5000}
  - name: recovery after the EMCY
    expect:
      safety_event: {cause: emcy, node: 12}
      brakes: {joints: [11, 12, 13, 14, 15, 16], status: engaged}
      state: motors_stopped
      within_s: 0.1                     # the brakes take ~50 ms to close
  - inject: {node: 12, fault: emcy, clear: true}

  # 3. a motor overheats beyond 0x2010:7: fault bit 11, FAULT and EMCY 0x4310
  - start_motors: {joints: [21, 22], mode: position}
  - release_brakes
  - name: drive 22 overheats
    inject: {node: 22, fault: over_temperature, delta_degC: 120}
  - name: recovery after the over-temperature
    expect:
      safety_event: {cause: emcy, node: 22}
      brakes: {joints: [21, 22], status: engaged}
      state: motors_stopped
      within_s: 0.1
  - inject: {node: 22, fault: over_temperature, clear: true}

  # 4. the brake of drive 34 does not open: the release is refused (fault bit 3, EMCY
  #    0x7121), timed from the release demand
  - inject: {node: 34, fault: brake_stuck}
  - start_motors: {joints: [33, 34], mode: position}
  - name: release with a stuck brake
    release_brakes: {expect_refusal: true}
  - name: recovery after the stuck brake
    expect:
      safety_event: {cause: emcy, node: 34}
      brakes: {joints: [33, 34], status: engaged}
      state: motors_stopped
      within_s: 0.5
  - inject: {fault: all, clear: true}

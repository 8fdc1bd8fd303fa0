<?xml version="1.0"?>
<!--
  Bearing-only leader-follower formation control (Han et al., PLoS ONE 2017).
  Project dialect: message ids 59000-59099. Physical quantities that feed the
  control loop are `double` so a multi-process lockstep run is bit-identical to
  an in-process float64 run; covariances are `float`; counters are uint32.
  Regenerate with: python -m protocol.dialect.generate
-->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>59</dialect>
  <enums>
    <enum name="FORMATION_MODE">
      <description>Operating mode of a formation agent, reported in AGENT_STATUS.</description>
      <entry value="0" name="FORMATION_MODE_OK">
        <description>Estimator and controller running on fresh data.</description>
      </entry>
      <entry value="1" name="FORMATION_MODE_COASTING">
        <description>Measurements or leader command stale; propagating the last estimate/command.</description>
      </entry>
      <entry value="2" name="FORMATION_MODE_FAILSAFE">
        <description>Data lost beyond the failsafe timeout; commanding zero velocity.</description>
      </entry>
      <entry value="3" name="FORMATION_MODE_WAITING">
        <description>Started, waiting for the scenario, the world or the leader.</description>
      </entry>
      <entry value="4" name="FORMATION_MODE_STOPPED">
        <description>Stopped (end of run).</description>
      </entry>
      <entry value="5" name="FORMATION_MODE_HOLD">
        <description>Held by the operator (OPERATOR_HOLD): commanding zero velocity, estimator running, until resumed.</description>
      </entry>
    </enum>
    <enum name="FAULT_ACTION">
      <description>What a fault plan's event does (FAULT_EVENT.action; docs/faults.md).</description>
      <entry value="0" name="FAULT_ACTION_KILL"><description>SIGKILL the target process.</description></entry>
      <entry value="1" name="FAULT_ACTION_TERM"><description>SIGTERM the target process.</description></entry>
      <entry value="2" name="FAULT_ACTION_STOP"><description>SIGSTOP the target, SIGCONT at the end.</description></entry>
      <entry value="3" name="FAULT_ACTION_RESTART"><description>SIGKILL the target, start it again at the end.</description></entry>
      <entry value="4" name="FAULT_ACTION_CLONE"><description>Start a second process with the target's id.</description></entry>
      <entry value="5" name="FAULT_ACTION_MISCONFIGURE"><description>Restart the target with a wrong signing key (the right one back at the end, if it has one).</description></entry>
      <entry value="6" name="FAULT_ACTION_DROP"><description>Link: frames not delivered.</description></entry>
      <entry value="7" name="FAULT_ACTION_DELAY"><description>Link: frames delivered later.</description></entry>
      <entry value="8" name="FAULT_ACTION_DUPLICATE"><description>Link: frames delivered twice.</description></entry>
      <entry value="9" name="FAULT_ACTION_REORDER"><description>Link: frames delivered after the next one.</description></entry>
      <entry value="10" name="FAULT_ACTION_CORRUPT"><description>Link: one byte of the frame flipped.</description></entry>
      <entry value="11" name="FAULT_ACTION_PARTITION"><description>Link: groups of processes cannot hear each other.</description></entry>
    </enum>
    <enum name="FAULT_PHASE">
      <description>Whether a FAULT_EVENT marks the start or the end of a fault.</description>
      <entry value="0" name="FAULT_PHASE_START"><description>The fault starts (an instantaneous one only has this).</description></entry>
      <entry value="1" name="FAULT_PHASE_END"><description>The fault ends (SIGCONT, the restart, the right key back, the link healed).</description></entry>
    </enum>
    <enum name="FAULT_TARGET">
      <description>The kind of process a FAULT_EVENT acts on.</description>
      <entry value="0" name="FAULT_TARGET_ROBOT"><description>The robot target_system.</description></entry>
      <entry value="1" name="FAULT_TARGET_WORLD"><description>The world.</description></entry>
      <entry value="2" name="FAULT_TARGET_RECORDER"><description>The recorder.</description></entry>
      <entry value="3" name="FAULT_TARGET_ROUTER"><description>The Zenoh router.</description></entry>
      <entry value="4" name="FAULT_TARGET_LINK"><description>The links, as the plan's entry selects them (applied by every process's transport).</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="59000" name="FORMATION_TICK">
      <description>Simulation clock tick from the world, sent after the measurements of step `step`; agents answer every step with UNICYCLE_COMMAND for the same step. Robots start a step on their own measurements; the tick is for the log, and for a leader without landmarks.</description>
      <field type="uint32_t" name="step">Simulation step index k (0-based).</field>
      <field type="double" name="sim_time_s" units="s">Simulation time at step k, seconds.</field>
      <field type="double" name="dt_s" units="s">Step length Tc, seconds.</field>
    </message>
    <message id="59001" name="LANDMARK_BEARING">
      <description>Bearing from a robot to a known landmark, in the robot body frame (what the robot's sensor sees).</description>
      <field type="uint32_t" name="step">Simulation step index k.</field>
      <field type="uint8_t" name="target_system">System id of the observing robot.</field>
      <field type="uint8_t" name="landmark_id">Landmark index in the scenario.</field>
      <field type="double" name="bearing_rad" units="rad">Bearing of the landmark in the robot body frame, radians, wrapped to [-pi, pi).</field>
      <field type="float" name="variance_rad2">Measurement noise variance, rad^2.</field>
      <field type="uint8_t" name="valid">1 if the landmark is in field of view and range, 0 otherwise (bearing then meaningless).</field>
    </message>
    <message id="59002" name="RELATIVE_OBSERVATION">
      <description>What a follower's sensor sees of its leader: bearing phi and relative orientation alpha (Han et al. 2017).</description>
      <field type="uint32_t" name="step">Simulation step index k.</field>
      <field type="uint8_t" name="target_system">System id of the observing follower.</field>
      <field type="uint8_t" name="leader_id">System id of the observed leader.</field>
      <field type="double" name="phi_rad" units="rad">Bearing of the leader in the follower body frame, radians.</field>
      <field type="double" name="alpha_rad" units="rad">Relative orientation theta_leader - theta_follower, radians.</field>
      <field type="float" name="variance_phi_rad2">Noise variance of phi, rad^2.</field>
      <field type="float" name="variance_alpha_rad2">Noise variance of alpha, rad^2.</field>
      <field type="uint8_t" name="valid">1 if the leader is in field of view and range, 0 otherwise.</field>
      <extensions/>
      <field type="uint8_t" name="applied">What the world applied to the follower from step k-1 to k (its odometry): 0 not said (an older world), 1 nothing (stopped), 2 its command of step applied_step.</field>
      <field type="uint32_t" name="applied_step">With applied = 2: the step of the follower's command the world applied from step k-1 to k (k-1, or older when it held one).</field>
      <field type="uint8_t" name="leader_applied">The same for the observed leader (what its wheels did, as its broadcast odometry would say): 0 not said, 1 nothing (stopped), 2 its command of step leader_applied_step.</field>
      <field type="uint32_t" name="leader_applied_step">With leader_applied = 2: the step of the leader's command the world applied from step k-1 to k.</field>
    </message>
    <message id="59003" name="UNICYCLE_COMMAND">
      <description>Unicycle velocity command of a robot for a step; read by the world (to move it) and by its followers.</description>
      <field type="uint32_t" name="step">Simulation step index k the command answers.</field>
      <field type="uint8_t" name="target_system">System id of the commanded robot (usually the sender).</field>
      <field type="double" name="v_mps" units="m/s">Forward speed, m/s.</field>
      <field type="double" name="w_radps" units="rad/s">Turn rate, rad/s.</field>
      <extensions/>
      <field type="uint8_t" name="applied">The sender's odometry, for its followers: what the world applied to it from step k-1 to k, as its observation of step k said: 0 not said, 1 nothing (stopped), 2 its command of step applied_step.</field>
      <field type="uint32_t" name="applied_step">With applied = 2: the step of the sender's command the world applied from step k-1 to k.</field>
    </message>
    <message id="59004" name="POSE_ESTIMATE">
      <description>A robot's estimate of its own pose (leader particle filter), world frame.</description>
      <field type="uint32_t" name="step">Simulation step index k.</field>
      <field type="double" name="x_m" units="m">Estimated x, metres.</field>
      <field type="double" name="y_m" units="m">Estimated y, metres.</field>
      <field type="double" name="theta_rad" units="rad">Estimated heading, radians.</field>
      <field type="float[6]" name="covariance">Upper triangle of the 3x3 covariance of (x, y, theta), row-major: xx, xy, xtheta, yy, ytheta, thetatheta (m^2, m^2, m rad, m^2, m rad, rad^2).</field>
      <field type="float" name="n_eff">Effective number of particles 1/sum(w^2).</field>
      <field type="float" name="observability_sv">Smallest singular value of the observability matrix (observability index).</field>
    </message>
    <message id="59005" name="RELATIVE_STATE_ESTIMATE">
      <description>A follower's estimate of its relative state to its leader (UKF): range rho, bearing phi, relative orientation alpha.</description>
      <field type="uint32_t" name="step">Simulation step index k.</field>
      <field type="uint8_t" name="leader_id">System id of the leader.</field>
      <field type="double" name="rho_m" units="m">Estimated range to the leader, metres.</field>
      <field type="double" name="phi_rad" units="rad">Estimated bearing of the leader, radians.</field>
      <field type="double" name="alpha_rad" units="rad">Estimated relative orientation, radians.</field>
      <field type="float[6]" name="covariance">Upper triangle of the 3x3 covariance of (rho, phi, alpha), row-major: rr, rp, ra, pp, pa, aa (m^2, m rad, m rad, rad^2, rad^2, rad^2).</field>
    </message>
    <message id="59006" name="AGENT_STATUS">
      <description>Health and link counters of an agent process.</description>
      <field type="uint8_t" name="mode" enum="FORMATION_MODE">Operating mode.</field>
      <field type="uint32_t" name="rx_frames">Frames received and accepted.</field>
      <field type="uint32_t" name="rx_rejected">Frames rejected (CRC, signature, replay, value checks...).</field>
      <field type="uint32_t" name="rx_lost">Frames lost according to sequence numbers.</field>
      <field type="uint32_t" name="tx_frames">Frames sent.</field>
      <field type="uint32_t" name="missed_deadlines">Control steps that missed their deadline.</field>
      <field type="uint32_t" name="last_step">Last step processed.</field>
    </message>
    <message id="59007" name="TRUE_POSE">
      <description>Ground-truth pose of a robot from the world. For logging and evaluation only; never read by an agent.</description>
      <field type="uint32_t" name="step">Simulation step index k.</field>
      <field type="uint8_t" name="robot_id">System id of the robot.</field>
      <field type="double" name="x_m" units="m">True x, metres.</field>
      <field type="double" name="y_m" units="m">True y, metres.</field>
      <field type="double" name="theta_rad" units="rad">True heading, radians.</field>
    </message>
    <message id="59008" name="TRUE_POSES">
      <description>Ground-truth poses of up to 10 robots from the world in one frame (one frame per group of 10 robots per step, on the truth key of the group's first robot). Replaces one TRUE_POSE per robot; entries 0..count-1 are used, the others are 0. For logging and evaluation only; never read by an agent.</description>
      <field type="uint32_t" name="step">Simulation step index k.</field>
      <field type="uint8_t" name="count">Number of used entries (0..10).</field>
      <field type="uint8_t[10]" name="robot_id">System id of the robot of each entry.</field>
      <field type="double[10]" name="x_m" units="m">True x of each entry, metres.</field>
      <field type="double[10]" name="y_m" units="m">True y of each entry, metres.</field>
      <field type="double[10]" name="theta_rad" units="rad">True heading of each entry, radians.</field>
    </message>
    <message id="59009" name="FAULT_EVENT">
      <description>A fault plan's event as the launcher executed it (a process fault) or saw it begin or end (a link fault, applied by the processes themselves), at the world's step it saw. One per robot of a group target. For the log and the report; never read by a robot.</description>
      <field type="uint32_t" name="step">The world's newest step when the launcher executed the event.</field>
      <field type="double" name="sim_time_s" units="s">Simulation time of that step, seconds.</field>
      <field type="double" name="at_s" units="s">The time the plan set for this event (at_s, or at_s + duration_s for an end), seconds.</field>
      <field type="uint16_t" name="fault_index">Index of the entry in the scenario's fault plan.</field>
      <field type="uint8_t" name="action" enum="FAULT_ACTION">What the fault does.</field>
      <field type="uint8_t" name="phase" enum="FAULT_PHASE">Start or end.</field>
      <field type="uint8_t" name="target_kind" enum="FAULT_TARGET">The kind of process it acts on.</field>
      <field type="uint8_t" name="target_system">System id of the robot it acts on; 0 for any other target.</field>
    </message>
    <message id="59010" name="OPERATOR_HOLD">
      <description>An operator's request (a ground station, through the bridge deploy/gcs.py) that a robot, or every robot, hold (v = w = 0, estimator running) or resume. Sent by the bridge (system 253) on swarm/&lt;s&gt;/253/operator; a robot reports FORMATION_MODE_HOLD in AGENT_STATUS and HEARTBEAT while it holds.</description>
      <field type="uint8_t" name="target_system">System id of the robot to hold or resume; 0 for every robot.</field>
      <field type="uint8_t" name="hold">1: hold; 0: resume.</field>
      <field type="uint32_t" name="request_id">The sender's number for this request (robots log it).</field>
    </message>
    <message id="59011" name="LEADER_WAYPOINTS">
      <description>A mission for a waypoint leader, uploaded by a ground station (MISSION_ITEM_INT protocol, through the bridge deploy/gcs.py, system 253) on swarm/&lt;s&gt;/253/mission: the leader replaces its waypoints with these (world frame) and tracks them from the first. Entries 0..count-1 are used, the others are 0.</description>
      <field type="uint8_t" name="target_system">System id of the leader.</field>
      <field type="uint8_t" name="count">Number of used entries (0..12; 0: no waypoint left, the leader stops).</field>
      <field type="uint32_t" name="mission_id">The sender's number for this mission (the leader logs it).</field>
      <field type="double[12]" name="x_m" units="m">Waypoint x of each entry (world frame, east), metres.</field>
      <field type="double[12]" name="y_m" units="m">Waypoint y of each entry (world frame, north), metres.</field>
    </message>
  </messages>
</mavlink>

<?xml version="1.0"?>
<!--
  The pneumatic-muscle rig of the paper (Section V): a muscle hanging from a
  fixed anchor, lifting a 35 N load.  Frames follow REP 103 (z up, SI units).

  pm_base_link          the muscle's top anchor; the muscle hangs along -z.
  pm_muscle_link        the muscle body (fixed, visual only: it is drawn at the
                        equilibrium length and does not shorten with the joint).
  pm_contraction_joint  prismatic, axis +z.  Its position is the normalized
                        contraction of (2), q = x = x_s - x0: x_s is the
                        contraction of the muscle, x0 = 0.03 m the equilibrium
                        contraction under the 35 N load at P0 = 338.536 kPa
                        (Section V).  q > 0 contracts the muscle and lifts the
                        load, hence +z.  At q = 0 the load anchor sits at
                        z = -(L0 - x0) = -0.17 m below pm_base_link.
  pm_load_link          the load: M = 35 N / 9.80665 m/s^2 = 3.569 kg.

  Limits (must equal the shipped scenarios, pinned by tests/test_packaging.py):
    lower/upper = -/+ constraints.position_limit = k_s1 = 0.02 m, so
                  x_s = x0 + q stays in [0.01, 0.05] m (0.05 m is the maximum
                  contraction of the paper's muscle);
    velocity    = constraints.velocity_limit = k_s2 = 0.15 m/s;
    effort      = 542.4592 N, the contractile force F(P0) = 0.0022 P0 - 202.32
                  of model (1) at the nominal pressure: the paper gives no
                  supply pressure, so no larger force is claimed.

  Geometry the paper does not give, chosen for display only (it enters no
  model): rest length L0 = 0.20 m (the 0.05 m maximum contraction is then
  25 % of L0, typical of a fluidic muscle), muscle radius 0.01 m, and the load
  as a solid cylinder r = 0.04 m, h = 0.09 m, whose inertia is given below
  (Ixx = Iyy = M (3 r^2 + h^2) / 12, Izz = M r^2 / 2, about its centre).
-->
<robot name="pm_rig">
  <link name="pm_base_link"/>

  <joint name="pm_muscle_mount_joint" type="fixed">
    <parent link="pm_base_link"/>
    <child link="pm_muscle_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="pm_muscle_link">
    <visual>
      <origin xyz="0 0 -0.085" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.01" length="0.17"/>
      </geometry>
    </visual>
  </link>

  <joint name="pm_contraction_joint" type="prismatic">
    <parent link="pm_base_link"/>
    <child link="pm_load_link"/>
    <origin xyz="0 0 -0.17" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.02" upper="0.02" velocity="0.15" effort="542.4592"/>
  </joint>

  <link name="pm_load_link">
    <inertial>
      <origin xyz="0 0 -0.045" rpy="0 0 0"/>
      <mass value="3.569006745422749"/>
      <inertia ixx="0.0038366822513294548" ixy="0" ixz="0"
               iyy="0.0038366822513294548" iyz="0"
               izz="0.0028552053963381997"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.045" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.04" length="0.09"/>
      </geometry>
    </visual>
    <collision>
      <origin xyz="0 0 -0.045" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.04" length="0.09"/>
      </geometry>
    </collision>
  </link>
</robot>

//! asolv's own pouring scene as MJCF: TOTO's kinematics, dynamics, actuators, camera and task
//! layout (link frames, inertials, joint springs/damping/friction, servo gains, mug inertial,
//! container and table sizes), drawn with asolv's own primitive geometry instead of TOTO's
//! meshes. Numbers marked TOTO are its `franka_panda_pouring` model's.

use std::fmt::Write;

/// One Panda link: frame in its parent, inertial, and the hinge that moves it.
struct Link {
    name: &'static str,
    pos: [f64; 3],
    quat: [f64; 4],
    inertial_pos: [f64; 3],
    inertial_quat: [f64; 4],
    mass: f64,
    diag_inertia: [f64; 3],
    /// (class, springref, stiffness (None: class default 1), range)
    joint: Option<(&'static str, f64, Option<f64>, [f64; 2])>,
    /// Capsule through the link, in its frame (asolv's geometry): (from, to, radius).
    shape: &'static [([f64; 3], [f64; 3], f64)],
}

// TOTO's Panda (franka_sim by Vikash Kumar), link by link.
const LINKS: [Link; 8] = [
    Link {
        name: "panda0_link0",
        pos: [-0.15, 0.0, 0.52],
        quat: [1.0, 0.0, 0.0, 0.0],
        inertial_pos: [-0.0291898, -0.000879465, 0.0566032],
        inertial_quat: [0.00411744, 0.564916, 0.0132875, 0.825031],
        mass: 2.91242,
        diag_inertia: [0.0122527, 0.011364, 0.00827785],
        joint: None,
        shape: &[([0.0, 0.0, 0.0], [0.0, 0.0, 0.14], 0.07)],
    },
    Link {
        name: "panda0_link1",
        pos: [0.0, 0.0, 0.333],
        quat: [1.0, 0.0, 0.0, 0.0],
        inertial_pos: [1.1399e-05, -0.0312655, -0.0693733],
        inertial_quat: [0.98466, 0.174481, -0.000101815, 0.000347662],
        mass: 2.7063,
        diag_inertia: [0.0160285, 0.0150276, 0.00533183],
        joint: Some(("panda_arm", -0.145, Some(8.0), [-2.8773, 2.8773])),
        shape: &[([0.0, 0.0, -0.19], [0.0, 0.0, -0.04], 0.065), ([0.0, 0.0, 0.0], [0.0, -0.05, 0.0], 0.06)],
    },
    Link {
        name: "panda0_link2",
        pos: [0.0, 0.0, 0.0],
        quat: [0.707107, -0.707107, 0.0, 0.0],
        inertial_pos: [-1.31766e-05, -0.0703216, 0.0311782],
        inertial_quat: [0.57484, 0.818266, -6.05764e-05, -6.61626e-05],
        mass: 2.73046,
        diag_inertia: [0.0163724, 0.0153528, 0.0053937],
        joint: Some(("panda_arm", -0.67, Some(5.0), [-1.7428, 1.7428])),
        shape: &[([0.0, 0.0, -0.05], [0.0, 0.0, 0.05], 0.06), ([0.0, -0.03, 0.0], [0.0, -0.19, 0.0], 0.06)],
    },
    Link {
        name: "panda0_link3",
        pos: [0.0, -0.316, 0.0],
        quat: [0.707107, 0.707107, 0.0, 0.0],
        inertial_pos: [0.0443483, 0.0249283, -0.03813],
        inertial_quat: [0.0615263, 0.349824, 0.234291, 0.904956],
        mass: 2.04104,
        diag_inertia: [0.0087048, 0.00852619, 0.00365919],
        joint: Some(("panda_arm", -0.052, Some(5.0), [-2.8773, 2.8773])),
        shape: &[([0.0, 0.0, -0.12], [0.0, 0.0, -0.02], 0.06), ([0.0, 0.0, 0.0], [0.0825, 0.0, 0.0], 0.055)],
    },
    Link {
        name: "panda0_link4",
        pos: [0.0825, 0.0, 0.0],
        quat: [0.707107, 0.707107, 0.0, 0.0],
        inertial_pos: [-0.0385503, 0.0395256, 0.0247162],
        inertial_quat: [0.813566, 0.465041, 0.309792, 0.160858],
        mass: 2.08129,
        diag_inertia: [0.00900688, 0.00883179, 0.00377335],
        joint: Some(("panda_arm", -1.56, Some(10.0), [-3.0018, -0.1398])),
        shape: &[([0.0, 0.0, -0.05], [0.0, 0.0, 0.05], 0.055), ([0.0, 0.0, 0.0], [-0.0825, 0.1, 0.0], 0.055)],
    },
    Link {
        name: "panda0_link5",
        pos: [-0.0825, 0.384, 0.0],
        quat: [0.707107, -0.707107, 0.0, 0.0],
        inertial_pos: [-6.36776e-05, 0.0384124, -0.10997],
        inertial_quat: [0.990767, -0.135571, 0.000963106, 0.000694406],
        mass: 3.00049,
        diag_inertia: [0.0261858, 0.0252422, 0.00534818],
        joint: Some(("panda_forearm", 0.01, None, [-2.8773, 2.8773])),
        shape: &[([0.0, 0.0, -0.26], [0.0, 0.0, -0.02], 0.055), ([0.0, 0.08, -0.24], [0.0, 0.08, -0.1], 0.03)],
    },
    Link {
        name: "panda0_link6",
        pos: [0.0, 0.0, 0.0],
        quat: [0.500398, 0.5, -0.499602, 0.5],
        inertial_pos: [0.0510023, 0.00693267, 0.00616899],
        inertial_quat: [-0.0460841, 0.754362, 0.044494, 0.653325],
        mass: 1.3235,
        diag_inertia: [0.00401813, 0.00328514, 0.00207945],
        joint: Some(("panda_forearm", 0.7, None, [-1.5683, 2.1616])),
        shape: &[([0.0, 0.0, -0.04], [0.0, 0.0, 0.02], 0.05), ([0.0, 0.0, 0.0], [0.088, 0.0, 0.0], 0.045)],
    },
    Link {
        name: "panda0_link7",
        pos: [0.088, 0.0, 0.0],
        quat: [0.653541, 0.653021, -0.270491, 0.270706],
        inertial_pos: [0.0103614, 0.0103596, 0.0791078],
        inertial_quat: [0.63547, 0.278021, -0.670462, 0.263369],
        mass: 0.2,
        diag_inertia: [0.000305585, 0.000253055, 0.000133979],
        joint: Some(("panda_forearm", -0.91, Some(0.0), [-2.8773, 2.8773])),
        shape: &[([0.0, 0.0, -0.01], [0.0, 0.0, 0.09], 0.045)],
    },
];

/// TOTO's position servos: (name, ctrlrange, force limit, kp).
const SERVOS: [(&str, [f64; 2], f64, f64); 7] = [
    ("panda0_joint1", [-1.0, 1.0], 86.0, 870.0),
    ("panda0_joint2", [-0.5, 1.0], 86.0, 870.0),
    ("panda0_joint3", [-2.88, 2.88], 86.0, 870.0),
    ("panda0_joint4", [-3.06, -0.05], 86.0, 870.0),
    ("panda0_joint5", [-2.88, 2.88], 18.0, 120.0),
    ("panda0_joint6", [-1.58, 2.17], 18.0, 120.0),
    ("panda0_joint7", [-3.66, 2.09], 18.0, 120.0),
];

fn v<const N: usize>(x: [f64; N]) -> String {
    x.iter().map(|a| format!("{a}")).collect::<Vec<_>>().join(" ")
}

/// Visual and collision geoms of a link from its capsules.
fn link_geoms(out: &mut String, shape: &[([f64; 3], [f64; 3], f64)], indent: &str) {
    for (a, b, r) in shape {
        let same = a.iter().zip(b).all(|(x, y)| x == y);
        let kind = if same { format!("type=\"sphere\" size=\"{r}\" pos=\"{}\"", v(*a)) } else { format!("type=\"capsule\" size=\"{r}\" fromto=\"{} {}\"", v(*a), v(*b)) };
        let _ = writeln!(out, "{indent}<geom class=\"panda_viz\" {kind}/>");
        let _ = writeln!(out, "{indent}<geom class=\"panda_col\" {kind}/>");
    }
}

/// The mug: asolv's own ceramic cup built from a disc and 12 wall staves (inner radius about
/// 3.7 cm, 8 cm tall, opening along +z in its frame) with a handle; TOTO's pinned inertial.
fn mug(out: &mut String, indent: &str) {
    let _ = writeln!(
        out,
        "{indent}<body name=\"mug_0\" pos=\"0 0 0.25\" quat=\"-0.653098 -0.271041 -0.653098 0.271041\">\n\
         {indent}  <inertial mass=\"{}\" pos=\"{}\" quat=\"{}\" diaginertia=\"{}\"/>",
        crate::scene::MUG_MASS,
        v(crate::scene::MUG_INERTIAL_POS),
        v(crate::scene::MUG_INERTIAL_QUAT),
        v(crate::scene::MUG_DIAG_INERTIA)
    );
    let mut parts = vec![("cylinder".to_string(), "0.043 0.005".to_string(), [0.0, 0.0, -0.033], 0.0)];
    for k in 0..12 {
        let a = k as f64 * std::f64::consts::TAU / 12.0;
        parts.push(("box".into(), "0.006 0.0118 0.04".into(), [0.0425 * a.cos(), 0.0425 * a.sin(), 0.002], a));
    }
    parts.push(("box".into(), "0.006 0.006 0.022".into(), [0.06, -0.003, 0.008], 0.0));
    for (i, (kind, size, pos, angle)) in parts.iter().enumerate() {
        let quat = format!("{} 0 0 {}", (angle / 2.0).cos(), (angle / 2.0).sin());
        let common = format!("type=\"{kind}\" size=\"{size}\" pos=\"{}\" quat=\"{quat}\"", v(*pos));
        let _ = writeln!(out, "{indent}  <geom name=\"mug_col_{i}\" {common} condim=\"4\" margin=\"0.003\" group=\"3\"/>");
        let _ = writeln!(out, "{indent}  <geom {common} contype=\"0\" conaffinity=\"0\" group=\"1\" material=\"ceramic\"/>");
    }
    let _ = writeln!(out, "{indent}</body>");
}

fn fingers(out: &mut String, indent: &str) {
    for (side, sign, joint) in [("left", 1.0, "panda0_finger_joint1"), ("right", -1.0, "panda0_finger_joint2")] {
        let _ = writeln!(
            out,
            "{indent}<body name=\"panda0_{side}finger\" childclass=\"panda_finger\" pos=\"0 0 0.1654\" quat=\"0.92388 0 0 -0.382683\">\n\
             {indent}  <inertial pos=\"{} 0.0118731 0.0434103\" quat=\"0.705868 {} {} 0.706962\" mass=\"0.0927059\" diaginertia=\"6.57134e-05 6.09611e-05 1.09932e-05\"/>\n\
             {indent}  <joint name=\"{joint}\" pos=\"0 1 0\" axis=\"0 {sign} 0\" type=\"slide\" range=\"0 0.04\"/>\n\
             {indent}  <geom class=\"panda_viz\" type=\"box\" size=\"0.01 0.009 0.026\" pos=\"0 {} 0.028\"/>\n\
             {indent}  <geom type=\"box\" size=\"0.0185 0.012 0.0175\" pos=\"0 {} 0.015\"/>\n\
             {indent}  <geom type=\"capsule\" size=\"0.009 0.012\" pos=\"0 {} 0.05\" quat=\"0.707107 0 0.707107 0\"/>\n\
             {indent}</body>",
            -1.57863e-05 * sign,
            0.0310348 * sign,
            -0.0314925 * sign,
            0.012 * sign,
            0.014 * sign,
            0.011 * sign,
        );
    }
}

/// The whole scene.
pub fn pouring_scene() -> String {
    let mut s = String::new();
    s.push_str(
        r#"<mujoco model="asolv_pouring">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="Euler"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="0" offsamples="0"/>
  </visual>
  <default>
    <default class="panda">
      <joint limited="true" stiffness="1" frictionloss="100"/>
      <general ctrllimited="true" forcelimited="true" biastype="affine"/>
      <default class="panda_viz">
        <geom contype="0" conaffinity="0" group="1" material="panda_white"/>
      </default>
      <default class="panda_col">
        <!-- asolv's capsules overlap across joints where TOTO's meshes do not: the arm's
             collision geoms (contype 2) touch only the spheres (conaffinity 3). -->
        <geom group="3" contype="2" conaffinity="0"/>
      </default>
      <default class="panda_arm">
        <joint damping="100"/>
      </default>
      <default class="panda_forearm">
        <joint damping="10"/>
      </default>
      <default class="panda_finger">
        <joint stiffness="0" armature="5" damping="100" frictionloss="0"/>
        <geom conaffinity="0" condim="6" group="3" friction="1 0.5 0.0001" solref="0.01 1" solimp="0.8 0.9 0.001 0.5 2" margin="0.001"/>
      </default>
    </default>
  </default>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.9 0.9 1" rgb2="0.2 0.3 0.4" width="256" height="1536"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.45 0.37 0.3" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8" reflectance="0.05"/>
    <material name="table" rgba="0.92 0.92 0.9 1" specular="0.2"/>
    <material name="metal" rgba="0.6 0.62 0.65 1" specular="0.8" shininess="0.8"/>
    <material name="panda_white" rgba="0.95 0.97 0.92 1" specular="0.3"/>
    <material name="panda_dark" rgba="0.25 0.25 0.27 1"/>
    <material name="ceramic" rgba="0.85 0.3 0.25 1" specular="0.4"/>
    <material name="tank" rgba="0.9 0.9 0.3 1"/>
  </asset>
  <worldbody>
    <geom name="ground" type="plane" size="5 5 10" material="floor"/>
    <light name="light1" pos="1 1 4" dir="0 -0.14834 -0.988936" castshadow="false" diffuse="0.8 0.8 0.8"/>
    <light name="light2" pos="-3 -3 4" dir="0 -0.14834 -0.988936" castshadow="false" diffuse="0.8 0.8 0.8"/>
    <camera name="newerview" pos="0 -1.3 2" xyaxes="1 0 0 0 0.788 0.616" fovy="45"/>
"#,
    );
    // The arm: each link nested in the previous one.
    let mut indent = String::from("    ");
    for (i, l) in LINKS.iter().enumerate() {
        let class = if i == 0 { " childclass=\"panda\"" } else { "" };
        let _ = writeln!(s, "{indent}<body name=\"{}\"{class} pos=\"{}\" quat=\"{}\">", l.name, v(l.pos), v(l.quat));
        let _ = writeln!(
            s,
            "{indent}  <inertial pos=\"{}\" quat=\"{}\" mass=\"{}\" diaginertia=\"{}\"/>",
            v(l.inertial_pos),
            v(l.inertial_quat),
            l.mass,
            v(l.diag_inertia)
        );
        if let Some((class, springref, stiffness, range)) = l.joint {
            let stiff = stiffness.map_or(String::new(), |k| format!(" stiffness=\"{k}\""));
            let _ = writeln!(
                s,
                "{indent}  <joint name=\"panda0_joint{i}\" class=\"{class}\" axis=\"0 0 1\" springref=\"{springref}\"{stiff} range=\"{}\"/>",
                v(range)
            );
        }
        link_geoms(&mut s, l.shape, &format!("{indent}  "));
        indent.push_str("  ");
    }
    // The hand (TOTO's franka_gripper inertial), fingers set open, and the mug it holds.
    let _ = writeln!(
        s,
        "{indent}<body name=\"franka_gripper\">\n\
         {indent}  <inertial pos=\"-0.000437158 -0.000433247 0.13093\" quat=\"0.274283 0.267014 0.64485 0.661545\" mass=\"0.81909\" diaginertia=\"0.0027796 0.00251652 0.000557482\"/>\n\
         {indent}  <geom class=\"panda_viz\" type=\"box\" size=\"0.025 0.1 0.03\" pos=\"0 0 0.135\" quat=\"0.92388 0 0 -0.382683\"/>\n\
         {indent}  <geom class=\"panda_col\" type=\"box\" size=\"0.025 0.1 0.03\" pos=\"0 0 0.135\" quat=\"0.92388 0 0 -0.382683\"/>\n\
         {indent}  <geom class=\"panda_viz\" type=\"cylinder\" size=\"0.04 0.01\" pos=\"0 0 0.1\" material=\"panda_dark\"/>\n\
         {indent}  <site name=\"end_effector\" pos=\"0 0 0.262\" quat=\"0.92388 0 0 -0.382683\" size=\"0.01\"/>"
    );
    let inner = format!("{indent}  ");
    fingers(&mut s, &inner);
    mug(&mut s, &inner);
    let _ = writeln!(s, "{indent}</body>");
    for _ in LINKS.iter() {
        indent.truncate(indent.len() - 2);
        let _ = writeln!(s, "{indent}</body>");
    }
    // Table (top at z 0.525), container (TOTO's water_tank: floor 0.075 half-size, walls 6 cm).
    s.push_str(
        r#"    <body name="table" pos="0 0 0.5">
      <geom name="table_top" type="box" size="0.6 0.6 0.025" friction="1 0.5 0.01" material="table"/>
      <geom type="cylinder" size="0.025 0.4875" pos="0.5 0.5 -0.4875" contype="0" conaffinity="0" material="metal"/>
      <geom type="cylinder" size="0.025 0.4875" pos="-0.5 0.5 -0.4875" contype="0" conaffinity="0" material="metal"/>
      <geom type="cylinder" size="0.025 0.4875" pos="-0.5 -0.5 -0.4875" contype="0" conaffinity="0" material="metal"/>
      <geom type="cylinder" size="0.025 0.4875" pos="0.5 -0.5 -0.4875" contype="0" conaffinity="0" material="metal"/>
    </body>
    <body name="water_tank" pos="0.42 -0.1 0.55">
      <geom name="tank_floor" type="box" size="0.075 0.075 0.012" pos="0 0 0.003" material="tank"/>
      <geom name="tank_wall_px" type="box" size="0.012 0.075 0.03" pos="0.072 0 0.03" material="tank"/>
      <geom name="tank_wall_py" type="box" size="0.075 0.012 0.03" pos="0 0.072 0.03" material="tank"/>
      <geom name="tank_wall_nx" type="box" size="0.012 0.075 0.03" pos="-0.072 0 0.03" material="tank"/>
      <geom name="tank_wall_ny" type="box" size="0.075 0.012 0.03" pos="0 -0.072 0.03" material="tank"/>
    </body>
"#,
    );
    // 12 frictionless spheres (TOTO's particles: radius 1 cm, water density, slide joints).
    for i in 0..12 {
        let pos = [0.5 + 0.012 * (i % 2) as f64, -0.3 + 0.012 * ((i / 2) % 2) as f64, 1.0 + 0.012 * (i / 4) as f64];
        let _ = writeln!(
            s,
            "    <body name=\"sphere_{i}\" pos=\"{}\">\n\
             \x20     <joint type=\"slide\" axis=\"1 0 0\" group=\"3\" damping=\"0.01\"/>\n\
             \x20     <joint type=\"slide\" axis=\"0 1 0\" group=\"3\" damping=\"0.01\"/>\n\
             \x20     <joint type=\"slide\" axis=\"0 0 1\" group=\"3\" damping=\"0.01\"/>\n\
             \x20     <geom name=\"sphere_{i}\" type=\"sphere\" size=\"0.01\" condim=\"1\" priority=\"1\" conaffinity=\"3\" rgba=\"0.32 0.36 0.98 1\"/>\n\
             \x20   </body>",
            v(pos)
        );
    }
    s.push_str("  </worldbody>\n  <actuator>\n");
    for (joint, range, force, kp) in SERVOS {
        let _ = writeln!(
            s,
            "    <general name=\"{joint}\" class=\"panda\" joint=\"{joint}\" ctrlrange=\"{}\" forcerange=\"{} {force}\" gainprm=\"{kp}\" biasprm=\"0 -{kp} 0\"/>",
            v(range),
            -force
        );
    }
    s.push_str("  </actuator>\n</mujoco>\n");
    s
}

//! The RTDE output variables the simulated controller offers, as a UR e-Series
//! (PolyScope 5.11) offers them: every name a client such as SDU's `ur_rtde`
//! (`RTDEReceiveInterface`) subscribes to by default, with the controller's types (UR's
//! RTDE guide). A name it does not know is answered `NOT_FOUND`, as a controller does.

use crate::rtde::{self, RobotState};

/// The RTDE type of output variable `name`; `None` for a name the controller does not
/// offer (answered `NOT_FOUND`).
pub fn output_type(name: &str) -> Option<&'static str> {
    let reg = |prefix: &str| {
        name.strip_prefix(prefix)
            .and_then(|n| n.parse::<u32>().ok())
            .is_some_and(|n| n < 48)
    };
    Some(match name {
        "timestamp"
        | "actual_execution_time"
        | "speed_scaling"
        | "target_speed_fraction"
        | "actual_momentum"
        | "actual_main_voltage"
        | "actual_robot_voltage"
        | "actual_robot_current"
        | "standard_analog_input0"
        | "standard_analog_input1"
        | "standard_analog_output0"
        | "standard_analog_output1"
        | "payload" => "DOUBLE",
        "target_q"
        | "target_qd"
        | "target_qdd"
        | "target_current"
        | "target_moment"
        | "actual_q"
        | "actual_qd"
        | "actual_current"
        | "joint_control_output"
        | "actual_TCP_pose"
        | "actual_TCP_speed"
        | "actual_TCP_force"
        | "target_TCP_pose"
        | "target_TCP_speed"
        | "joint_temperatures"
        | "actual_joint_voltage"
        | "ft_raw_wrench"
        | "payload_inertia"
        | "tcp_offset"
        | "actual_qdd"
        | "actual_current_as_torque" => "VECTOR6D",
        "actual_tool_accelerometer" | "payload_cog" | "elbow_position" | "elbow_velocity" => "VECTOR3D",
        "robot_mode" | "safety_mode" | "safety_status" => "INT32",
        "runtime_state" | "robot_status_bits" | "safety_status_bits" => "UINT32",
        "actual_digital_input_bits" | "actual_digital_output_bits" => "UINT64",
        "joint_mode" => "VECTOR6INT32",
        _ if reg("output_int_register_") => "INT32",
        _ if reg("output_double_register_") => "DOUBLE",
        _ => return None,
    })
}

fn f64s(out: &mut Vec<u8>, v: &[f64]) {
    v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes()));
}

/// Appends the big-endian value of `name` (whose type [`output_type`] gave) for the
/// state `s` of the simulated arm: the arm's pose, joints, offset and modes; zero
/// velocities and forces (the simulated arm reports no dynamics), nominal voltages.
pub fn pack_output(out: &mut Vec<u8>, name: &str, s: &RobotState) {
    let normal = s.safety_status == rtde::SAFETY_NORMAL;
    match name {
        "timestamp" => f64s(out, &[s.timestamp_s]),
        "actual_q" | "target_q" => f64s(out, &s.q),
        "actual_TCP_pose" | "target_TCP_pose" => f64s(out, &s.tcp_pose),
        "tcp_offset" => f64s(out, &s.tcp_offset),
        "speed_scaling" | "target_speed_fraction" => f64s(out, &[1.0]),
        "actual_main_voltage" | "actual_robot_voltage" => f64s(out, &[48.0]),
        "joint_temperatures" => f64s(out, &[30.0; 6]),
        "actual_joint_voltage" => f64s(out, &[48.0; 6]),
        "robot_mode" => out.extend_from_slice(&s.robot_mode.to_be_bytes()),
        // safety_mode and safety_status share the codes (1 normal, 3 protective stop).
        "safety_mode" | "safety_status" => out.extend_from_slice(&s.safety_status.to_be_bytes()),
        "runtime_state" => out.extend_from_slice(&s.runtime_state.to_be_bytes()),
        // Bits: power on, program running, teach button, power button.
        "robot_status_bits" => {
            out.extend_from_slice(&(1u32 | ((s.runtime_state == rtde::RUNTIME_PLAYING) as u32) << 1).to_be_bytes())
        }
        // Bit 0 normal mode, bit 2 protective stop.
        "safety_status_bits" => out.extend_from_slice(&(if normal { 1u32 } else { 1 << 2 }).to_be_bytes()),
        // JOINT_RUNNING_MODE = 253 on every joint.
        "joint_mode" => (0..6).for_each(|_| out.extend_from_slice(&253i32.to_be_bytes())),
        n => match output_type(n) {
            Some("DOUBLE") => f64s(out, &[0.0]),
            Some("VECTOR6D") => f64s(out, &[0.0; 6]),
            Some("VECTOR3D") => f64s(out, &[0.0; 3]),
            Some("INT32") | Some("UINT32") => out.extend_from_slice(&[0; 4]),
            Some("UINT64") => out.extend_from_slice(&[0; 8]),
            _ => {}
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ur_rtde 1.6.5's default recipe for a 5.11 controller (58 names).
    const UR_RTDE_DEFAULT: &str = "timestamp,target_q,target_qd,target_qdd,target_current,target_moment,actual_q,actual_qd,actual_current,joint_control_output,actual_TCP_pose,actual_TCP_speed,actual_TCP_force,target_TCP_pose,target_TCP_speed,actual_digital_input_bits,joint_temperatures,actual_execution_time,robot_mode,joint_mode,safety_mode,actual_tool_accelerometer,speed_scaling,target_speed_fraction,actual_momentum,actual_main_voltage,actual_robot_voltage,actual_robot_current,actual_joint_voltage,actual_digital_output_bits,runtime_state,standard_analog_input0,standard_analog_input1,standard_analog_output0,standard_analog_output1,robot_status_bits,safety_status_bits,ft_raw_wrench,payload,payload_cog,payload_inertia,output_int_register_2,output_int_register_12,output_int_register_13,output_int_register_14,output_int_register_15,output_int_register_16,output_int_register_17,output_int_register_18,output_int_register_19,output_double_register_12,output_double_register_13,output_double_register_14,output_double_register_15,output_double_register_16,output_double_register_17,output_double_register_18,output_double_register_19";

    #[test]
    fn every_name_of_ur_rtdes_default_recipe_is_offered_with_its_size() {
        let s = RobotState {
            timestamp_s: 1.0,
            tcp_pose: [0.1, 0.2, 0.3, 0.0, 3.0, 0.0],
            q: [0.0, -1.5, 1.5, -1.5, -1.57, 0.0],
            robot_mode: 7,
            safety_status: 1,
            tcp_offset: [0.0; 6],
            runtime_state: 1,
        };
        let names: Vec<&str> = UR_RTDE_DEFAULT.split(',').collect();
        assert_eq!(names.len(), 58);
        for n in names {
            let t = output_type(n).unwrap_or_else(|| panic!("{n} not offered"));
            let mut b = Vec::new();
            pack_output(&mut b, n, &s);
            assert_eq!(Some(b.len()), rtde::type_size(t), "{n}: {t}");
        }
        assert_eq!(output_type("ft_raw_wrenchh"), None);
        assert_eq!(output_type("output_int_register_99"), None);
    }
}

//! A remote-guidance message as JSON (Foxglove's `json` client-publish encoding: the ROS 2
//! message's fields by name, as Foxglove's Publish and Teleop panels write them) written in
//! CDR, so that it travels and decodes as every other ingress's. A field missing reads as
//! ROS 2's default (0, "", empty); a field of the wrong type, a non-number where a number
//! belongs, or a message that is not an object is an error naming the field.

use rehab_recording::cdr::CdrWriter;
use serde_json::Value;

use super::TeleopType;

fn number(v: &Value, path: &str) -> Result<f64, String> {
    match v {
        Value::Null => Ok(0.0),
        Value::Number(n) => n
            .as_f64()
            .ok_or_else(|| format!("`{path}` is not a number")),
        _ => Err(format!("`{path}` is not a number")),
    }
}

fn vector3(w: &mut CdrWriter, v: &Value, path: &str) -> Result<(), String> {
    if !(v.is_object() || v.is_null()) {
        return Err(format!("`{path}` is not an object"));
    }
    for k in ["x", "y", "z"] {
        w.f64(number(&v[k], &format!("{path}.{k}"))?);
    }
    Ok(())
}

fn header(w: &mut CdrWriter, v: &Value) -> Result<(), String> {
    let h = &v["header"];
    let stamp = &h["stamp"];
    w.i32(number(&stamp["sec"], "header.stamp.sec")? as i32);
    w.u32(number(&stamp["nanosec"], "header.stamp.nanosec")? as u32);
    match &h["frame_id"] {
        Value::Null => w.string(""),
        Value::String(s) => w.string(s),
        _ => return Err("`header.frame_id` is not a string".into()),
    }
    Ok(())
}

fn sequence(w: &mut CdrWriter, v: &Value, path: &str) -> Result<(), String> {
    let items = match v {
        Value::Null => &Vec::new(),
        Value::Array(a) => a,
        _ => return Err(format!("`{path}` is not an array")),
    };
    if items.len() > 16 {
        return Err(format!("`{path}` has {} entries (at most 16)", items.len()));
    }
    w.u32(items.len() as u32);
    for (i, x) in items.iter().enumerate() {
        w.f64(number(x, &format!("{path}[{i}]"))?);
    }
    Ok(())
}

fn joint_jog(w: &mut CdrWriter, v: &Value) -> Result<(), String> {
    header(w, v)?;
    let names = match &v["joint_names"] {
        Value::Null => Vec::new(),
        Value::Array(a) if a.len() <= 16 => a.clone(),
        _ => return Err("`joint_names` is not an array of at most 16 names".into()),
    };
    w.u32(names.len() as u32);
    for (i, n) in names.iter().enumerate() {
        w.string(
            n.as_str()
                .ok_or(format!("`joint_names[{i}]` is not a string"))?,
        );
    }
    sequence(w, &v["displacements"], "displacements")?;
    sequence(w, &v["velocities"], "velocities")?;
    w.f64(number(&v["duration"], "duration")?);
    Ok(())
}

/// The CDR of a JSON message of type `ty`.
pub fn to_cdr(ty: TeleopType, v: &Value) -> Result<Vec<u8>, String> {
    if !v.is_object() {
        return Err(format!("a {} must be a JSON object", ty.ros2_name()));
    }
    let mut w = CdrWriter::new();
    match ty {
        TeleopType::Twist => {
            vector3(&mut w, &v["linear"], "linear")?;
            vector3(&mut w, &v["angular"], "angular")?;
        }
        TeleopType::TwistStamped => {
            header(&mut w, v)?;
            vector3(&mut w, &v["twist"]["linear"], "twist.linear")?;
            vector3(&mut w, &v["twist"]["angular"], "twist.angular")?;
        }
        TeleopType::PointStamped => {
            header(&mut w, v)?;
            vector3(&mut w, &v["point"], "point")?;
        }
        TeleopType::JointJog => joint_jog(&mut w, v)?,
        TeleopType::End => {}
    }
    Ok(w.into_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::teleop::decode;
    use rehab_wire::teleop::{frame, joint, kind};
    use serde_json::json;

    #[test]
    fn json_messages_decode_as_their_cdr_would() {
        let p = json!({"header": {"frame_id": "robot1/base_link"}, "point": {"x": 0.2, "y": 0.3}});
        let (s, why) = decode(
            TeleopType::PointStamped,
            &to_cdr(TeleopType::PointStamped, &p).unwrap(),
            "robot1",
            1024,
        );
        assert_eq!((why, s.kind, s.frame), (None, kind::TARGET, frame::BASE));
        assert_eq!(&s.values[..3], &[0.2, 0.3, 0.0]);
        let t = json!({"linear": {"x": 0.01}, "angular": {"z": 0.5}});
        let (s, _) = decode(
            TeleopType::Twist,
            &to_cdr(TeleopType::Twist, &t).unwrap(),
            "robot1",
            1024,
        );
        assert_eq!(s.values, [0.01, 0.0, 0.0, 0.0, 0.0, 0.5]);
        let j = json!({"joint_names": ["elbow"], "velocities": [0.1]});
        let (s, why) = decode(
            TeleopType::JointJog,
            &to_cdr(TeleopType::JointJog, &j).unwrap(),
            "robot1",
            1024,
        );
        assert_eq!((why, s.joints[0], s.values[0]), (None, joint::ELBOW, 0.1));
    }

    #[test]
    fn a_wrong_field_is_named_and_nothing_panics() {
        let e = to_cdr(TeleopType::PointStamped, &json!({"point": {"x": "near"}})).unwrap_err();
        assert!(e.contains("`point.x`"), "{e}");
        let e = to_cdr(TeleopType::Twist, &json!([1, 2])).unwrap_err();
        assert!(e.contains("JSON object"), "{e}");
        let e = to_cdr(TeleopType::JointJog, &json!({"velocities": vec![0.0; 17]})).unwrap_err();
        assert!(e.contains("17 entries"), "{e}");
        let e = to_cdr(
            TeleopType::TwistStamped,
            &json!({"header": {"frame_id": 3}}),
        )
        .unwrap_err();
        assert!(e.contains("frame_id"), "{e}");
    }
}

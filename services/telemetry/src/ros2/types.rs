//! The ROS 2 message types the robot publishes (their Jazzy definitions) and their type hashes:
//! RIHS01, REP 2011 — SHA-256 over the JSON of the type's `TypeDescription` (the type, then
//! every type it references, sorted by name, each field as `type_id`, `capacity`,
//! `string_capacity`, `nested_type_name`; default values left out), written as Python's
//! `json.dumps` writes it (`", "` and `": "` between items). rmw_zenoh puts the hash in every
//! data key and liveliness token: a subscriber computes it from its own copy of the message
//! and hears nothing under another.

use sha2::{Digest, Sha256};

/// `type_description_interfaces/msg/FieldType` ids used here.
mod type_id {
    pub const NESTED: u8 = 1;
    pub const INT8: u8 = 2;
    pub const INT32: u8 = 6;
    pub const UINT32: u8 = 7;
    pub const FLOAT64: u8 = 11;
    pub const STRING: u8 = 17;
    /// Added to an element's id for an unbounded sequence (`float64[]`).
    pub const UNBOUNDED_SEQUENCE: u8 = 144;
}

/// A message type: its name (`pkg/msg/Type`) and fields, in order.
#[derive(Debug)]
pub struct MessageType {
    /// `pkg/msg/Type`.
    pub name: &'static str,
    /// Its fields, in order.
    pub fields: &'static [Field],
}

/// One field: its name, its type id, and the message type it nests, if any.
#[derive(Debug)]
pub struct Field {
    /// The field's name.
    pub name: &'static str,
    /// Its type id (REP 2011's field type ids).
    pub type_id: u8,
    /// The message type it nests, if any.
    pub nested: Option<&'static MessageType>,
}

const fn field(name: &'static str, type_id: u8) -> Field {
    Field {
        name,
        type_id,
        nested: None,
    }
}

const fn nested(name: &'static str, ty: &'static MessageType, sequence: bool) -> Field {
    let seq = if sequence {
        type_id::UNBOUNDED_SEQUENCE
    } else {
        0
    };
    Field {
        name,
        type_id: type_id::NESTED + seq,
        nested: Some(ty),
    }
}

const SEQ: u8 = type_id::UNBOUNDED_SEQUENCE;

/// `builtin_interfaces/msg/Time`.
pub static TIME: MessageType = MessageType {
    name: "builtin_interfaces/msg/Time",
    fields: &[
        field("sec", type_id::INT32),
        field("nanosec", type_id::UINT32),
    ],
};

/// `std_msgs/msg/Header`.
pub static HEADER: MessageType = MessageType {
    name: "std_msgs/msg/Header",
    fields: &[
        nested("stamp", &TIME, false),
        field("frame_id", type_id::STRING),
    ],
};

/// `sensor_msgs/msg/JointState`: the joints' positions, velocities and efforts.
pub static JOINT_STATE: MessageType = MessageType {
    name: "sensor_msgs/msg/JointState",
    fields: &[
        nested("header", &HEADER, false),
        field("name", type_id::STRING + SEQ),
        field("position", type_id::FLOAT64 + SEQ),
        field("velocity", type_id::FLOAT64 + SEQ),
        field("effort", type_id::FLOAT64 + SEQ),
    ],
};

/// `geometry_msgs/msg/Vector3`.
pub static VECTOR3: MessageType = MessageType {
    name: "geometry_msgs/msg/Vector3",
    fields: &[
        field("x", type_id::FLOAT64),
        field("y", type_id::FLOAT64),
        field("z", type_id::FLOAT64),
    ],
};

/// `geometry_msgs/msg/Quaternion`.
pub static QUATERNION: MessageType = MessageType {
    name: "geometry_msgs/msg/Quaternion",
    fields: &[
        field("x", type_id::FLOAT64),
        field("y", type_id::FLOAT64),
        field("z", type_id::FLOAT64),
        field("w", type_id::FLOAT64),
    ],
};

/// `geometry_msgs/msg/Transform`.
pub static TRANSFORM: MessageType = MessageType {
    name: "geometry_msgs/msg/Transform",
    fields: &[
        nested("translation", &VECTOR3, false),
        nested("rotation", &QUATERNION, false),
    ],
};

/// `geometry_msgs/msg/TransformStamped`.
pub static TRANSFORM_STAMPED: MessageType = MessageType {
    name: "geometry_msgs/msg/TransformStamped",
    fields: &[
        nested("header", &HEADER, false),
        field("child_frame_id", type_id::STRING),
        nested("transform", &TRANSFORM, false),
    ],
};

/// `tf2_msgs/msg/TFMessage`: the frames rviz2 draws.
pub static TF_MESSAGE: MessageType = MessageType {
    name: "tf2_msgs/msg/TFMessage",
    fields: &[nested("transforms", &TRANSFORM_STAMPED, true)],
};

/// `geometry_msgs/msg/Twist`: a jog (`cmd_vel`).
pub static TWIST: MessageType = MessageType {
    name: "geometry_msgs/msg/Twist",
    fields: &[
        nested("linear", &VECTOR3, false),
        nested("angular", &VECTOR3, false),
    ],
};

/// `geometry_msgs/msg/TwistStamped`: MoveIt Servo's `delta_twist_cmds`.
pub static TWIST_STAMPED: MessageType = MessageType {
    name: "geometry_msgs/msg/TwistStamped",
    fields: &[
        nested("header", &HEADER, false),
        nested("twist", &TWIST, false),
    ],
};

/// `geometry_msgs/msg/Point`.
pub static POINT: MessageType = MessageType {
    name: "geometry_msgs/msg/Point",
    fields: &[
        field("x", type_id::FLOAT64),
        field("y", type_id::FLOAT64),
        field("z", type_id::FLOAT64),
    ],
};

/// `geometry_msgs/msg/PointStamped`: rviz2's `clicked_point`, a target.
pub static POINT_STAMPED: MessageType = MessageType {
    name: "geometry_msgs/msg/PointStamped",
    fields: &[
        nested("header", &HEADER, false),
        nested("point", &POINT, false),
    ],
};

/// `control_msgs/msg/JointJog`: MoveIt Servo's `delta_joint_cmds`.
pub static JOINT_JOG: MessageType = MessageType {
    name: "control_msgs/msg/JointJog",
    fields: &[
        nested("header", &HEADER, false),
        field("joint_names", type_id::STRING + SEQ),
        field("displacements", type_id::FLOAT64 + SEQ),
        field("velocities", type_id::FLOAT64 + SEQ),
        field("duration", type_id::FLOAT64),
    ],
};

/// `std_msgs/msg/Int8`: MoveIt Servo's `status`.
pub static INT8: MessageType = MessageType {
    name: "std_msgs/msg/Int8",
    fields: &[field("data", type_id::INT8)],
};

impl MessageType {
    /// The name DDS (and so rmw_zenoh) gives the type: `sensor_msgs::msg::dds_::JointState_`.
    pub fn dds_name(&self) -> String {
        let (package, ty) = self.name.split_once("/msg/").unwrap_or(("", self.name));
        format!("{package}::msg::dds_::{ty}_")
    }

    /// The RIHS01 hash, `RIHS01_<64 hex digits>`.
    pub fn type_hash(&self) -> String {
        let digest = Sha256::digest(self.hash_input().as_bytes());
        let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
        format!("RIHS01_{hex}")
    }

    /// The JSON the hash is taken over.
    pub fn hash_input(&self) -> String {
        let mut referenced = Vec::new();
        self.collect_referenced(&mut referenced);
        referenced.sort_by_key(|t| t.name);
        referenced.dedup_by_key(|t| t.name);
        let referenced: Vec<String> = referenced.iter().map(|t| t.description()).collect();
        format!(
            "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
            self.description(),
            referenced.join(", ")
        )
    }

    fn collect_referenced(&self, out: &mut Vec<&'static MessageType>) {
        for f in self.fields {
            if let Some(t) = f.nested {
                out.push(t);
                t.collect_referenced(out);
            }
        }
    }

    /// `{"type_name": …, "fields": […]}`. The names are plain identifiers: nothing to escape.
    fn description(&self) -> String {
        let fields: Vec<String> = self
            .fields
            .iter()
            .map(|f| {
                format!(
                    "{{\"name\": \"{}\", \"type\": {{\"type_id\": {}, \"capacity\": 0, \
                     \"string_capacity\": 0, \"nested_type_name\": \"{}\"}}}}",
                    f.name,
                    f.type_id,
                    f.nested.map_or("", |t| t.name)
                )
            })
            .collect();
        format!(
            "{{\"type_name\": \"{}\", \"fields\": [{}]}}",
            self.name,
            fields.join(", ")
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// rmw_zenoh's design document gives `std_msgs/msg/String`'s hash: the algorithm, checked
    /// on a type whose hash ROS 2 publishes.
    #[test]
    fn the_hash_of_std_msgs_string_is_the_one_rmw_zenoh_documents() {
        static STRING: MessageType = MessageType {
            name: "std_msgs/msg/String",
            fields: &[field("data", type_id::STRING)],
        };
        assert_eq!(
            STRING.type_hash(),
            "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
    }

    /// Golden values for ROS 2 Jazzy (README, "ROS 2"): the ones hiroz 0.2.1 computes from its
    /// own bundled Jazzy messages (`hiroz_msgs::…::type_hash()`, read once on 2026-12-17), and
    /// the ones the Python ROS 2 peer of the integration tests computes from the message texts.
    #[test]
    fn the_published_types_hash_to_their_jazzy_values() {
        for (ty, hash) in [
            (&JOINT_STATE, JOINT_STATE_HASH),
            (&TF_MESSAGE, TF_MESSAGE_HASH),
        ] {
            assert_eq!(ty.type_hash(), hash, "{}", ty.name);
        }
    }

    const JOINT_STATE_HASH: &str =
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e";
    const TF_MESSAGE_HASH: &str =
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087";

    #[test]
    fn a_type_s_references_come_once_each_sorted_by_name() {
        let json = TF_MESSAGE.hash_input();
        let order: Vec<usize> = [
            "\"builtin_interfaces/msg/Time\", \"fields\"",
            "\"geometry_msgs/msg/Quaternion\", \"fields\"",
            "\"geometry_msgs/msg/Transform\", \"fields\"",
            "\"geometry_msgs/msg/TransformStamped\", \"fields\"",
            "\"geometry_msgs/msg/Vector3\", \"fields\"",
            "\"std_msgs/msg/Header\", \"fields\"",
        ]
        .iter()
        .map(|n| {
            json.find(n)
                .unwrap_or_else(|| panic!("{n} missing in {json}"))
        })
        .collect();
        assert!(order.windows(2).all(|w| w[0] < w[1]), "{json}");
        assert_eq!(
            json.matches("\"type_name\": \"std_msgs/msg/Header\"")
                .count(),
            1
        );
        assert_eq!(
            JOINT_STATE.dds_name(),
            "sensor_msgs::msg::dds_::JointState_"
        );
    }
}

//! rmw_zenoh's names (its `liveliness_utils.cpp` and `attachment_helpers.cpp`, Jazzy 0.2.4 and
//! later): the data key a topic's samples go on, the liveliness tokens by which ROS 2 discovers
//! nodes and publishers, an entity's GID, and the attachment every sample carries.
//!
//! - Data key: `<domain>/<topic without its outer '/'>/<dds type>/<RIHS01 hash>`; a topic's
//!   inner `/` stay.
//! - Token: `@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP>/<enclave>/<namespace>/<node>` and, for
//!   a publisher, `/<topic>/<dds type>/<hash>/<qos>`, with every `/` inside a name written `%`
//!   (the empty enclave and the root namespace are `%`).
//! - QoS: `reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease
//!   s,ns`, each field left empty where it equals rmw_zenoh's default (reliable, volatile,
//!   keep last 42, the rest infinite or automatic).
//! - GID: XXH3-128 of the entity's token, its low 64 bits then its high 64 bits, little endian.
//! - Attachment: the per-publisher sequence number (from 1) and the source time (ns since the
//!   epoch) as i64 little endian, then the GID as a 16-byte array (zenoh-ext: a length byte,
//!   16, then the bytes) — 33 bytes. A subscriber drops a sample without it.

use super::types::MessageType;

/// The root of rmw_zenoh's liveliness tokens.
pub const ADMIN_SPACE: &str = "@ros2_lv";
/// rmw_zenoh's default history depth: a QoS field equal to it is left empty.
const DEFAULT_DEPTH: u32 = 42;

/// `/` inside a name, as the token writes it.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// Who the node is, as its tokens say it.
#[derive(Debug, Clone)]
pub struct NodeName {
    /// The ROS 2 domain id.
    pub domain_id: u32,
    /// The Zenoh session's id, as Zenoh writes it.
    pub zid: String,
    /// The node's id within its session.
    pub nid: u32,
    /// Absolute: `/robot1` (or `/`).
    pub namespace: String,
    /// The node's name.
    pub name: String,
}

impl NodeName {
    /// The node's token (`NN`).
    pub fn node_token(&self) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{}/NN/%/{}/{}",
            self.domain_id,
            self.zid,
            self.nid,
            self.nid,
            mangle(&self.namespace),
            self.name
        )
    }

    /// A topic name relative to the node, made absolute (`joint_states` → `/robot1/joint_states`).
    pub fn resolve(&self, topic: &str) -> String {
        if topic.starts_with('/') {
            topic.into()
        } else if self.namespace == "/" {
            format!("/{topic}")
        } else {
            format!("{}/{topic}", self.namespace)
        }
    }
}

/// Which end of a topic an entity is, as its token says (`MP`, `MS`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endpoint {
    /// A publisher.
    Publisher,
    /// A subscription.
    Subscription,
}

impl Endpoint {
    fn code(self) -> &'static str {
        match self {
            Endpoint::Publisher => "MP",
            Endpoint::Subscription => "MS",
        }
    }
}

/// A publisher or subscription of the node: its entity id, absolute topic, type and history
/// depth.
#[derive(Debug, Clone)]
pub struct TopicName<'a> {
    /// A publisher or a subscription.
    pub endpoint: Endpoint,
    /// The node it belongs to.
    pub node: &'a NodeName,
    /// Its entity id within the session.
    pub id: u32,
    /// Its topic, absolute.
    pub topic: String,
    /// Its message type.
    pub ty: &'static MessageType,
    /// Its history depth (the QoS's).
    pub depth: u32,
}

impl TopicName<'_> {
    /// Where its samples go.
    pub fn data_key(&self) -> String {
        format!(
            "{}/{}/{}/{}",
            self.node.domain_id,
            self.topic.trim_matches('/'),
            self.ty.dds_name(),
            self.ty.type_hash()
        )
    }

    /// Its token (`MP` or `MS`), reliable and volatile.
    pub fn token(&self) -> String {
        let n = self.node;
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{}/{}/%/{}/{}/{}/{}/{}/{}",
            n.domain_id,
            n.zid,
            n.nid,
            self.id,
            self.endpoint.code(),
            mangle(&n.namespace),
            n.name,
            mangle(&self.topic),
            self.ty.dds_name(),
            self.ty.type_hash(),
            qos(self.depth)
        )
    }

    /// Its GID: XXH3-128 of its token.
    pub fn gid(&self) -> [u8; 16] {
        gid_of(&self.token())
    }
}

/// A reliable, volatile, keep-last QoS of this depth, as the token writes it.
pub fn qos(depth: u32) -> String {
    let depth = if depth == DEFAULT_DEPTH {
        String::new()
    } else {
        depth.to_string()
    };
    format!("::,{depth}:,:,:,,")
}

/// XXH3-128 of a token: low 64 bits, then high 64 bits, each little endian.
pub fn gid_of(token: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut gid = [0; 16];
    gid[..8].copy_from_slice(&(h as u64).to_le_bytes());
    gid[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    gid
}

/// A received sample's attachment: (sequence number, source time ns), if it is one.
pub fn parse_attachment(a: &[u8]) -> Option<(i64, i64)> {
    if a.len() != 33 || a[16] != 16 {
        return None;
    }
    let i = |k: usize| i64::from_le_bytes(a[k..k + 8].try_into().unwrap_or_default());
    Some((i(0), i(8)))
}

/// A sample's attachment: sequence number, source time (ns since the epoch), GID.
pub fn attachment(sequence: i64, source_ns: i64, gid: &[u8; 16]) -> [u8; 33] {
    let mut a = [0; 33];
    a[..8].copy_from_slice(&sequence.to_le_bytes());
    a[8..16].copy_from_slice(&source_ns.to_le_bytes());
    a[16] = 16;
    a[17..].copy_from_slice(gid);
    a
}

#[cfg(test)]
mod tests {
    use super::super::types::JOINT_STATE;
    use super::*;

    fn node() -> NodeName {
        NodeName {
            domain_id: 7,
            zid: "1234567890abcdef".into(),
            nid: 0,
            namespace: "/clinic/robot1".into(),
            name: "rehab_arm".into(),
        }
    }

    #[test]
    fn keys_keep_a_topic_s_slashes_and_tokens_mangle_them() {
        let n = node();
        let p = TopicName {
            endpoint: Endpoint::Publisher,
            node: &n,
            id: 1,
            topic: n.resolve("joint_states"),
            ty: &JOINT_STATE,
            depth: 10,
        };
        let hash = JOINT_STATE.type_hash();
        assert_eq!(
            p.data_key(),
            format!("7/clinic/robot1/joint_states/sensor_msgs::msg::dds_::JointState_/{hash}")
        );
        assert_eq!(
            p.token(),
            format!(
                "@ros2_lv/7/1234567890abcdef/0/1/MP/%/%clinic%robot1/rehab_arm/\
                 %clinic%robot1%joint_states/sensor_msgs::msg::dds_::JointState_/{hash}/::,10:,:,:,,"
            )
        );
        assert_eq!(
            n.node_token(),
            "@ros2_lv/7/1234567890abcdef/0/0/NN/%/%clinic%robot1/rehab_arm"
        );
        assert_eq!(n.resolve("/tf"), "/tf");
        assert_eq!(qos(42), "::,:,:,:,,");
    }

    #[test]
    fn the_attachment_is_33_bytes_in_zenoh_ext_s_layout() {
        let gid =
            gid_of("@ros2_lv/0/abc/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_/h/::,:,:,:,,");
        let a = attachment(3, 1_700_000_000_123_456_789, &gid);
        let mut ser = zenoh_ext::ZSerializer::new();
        ser.serialize(3i64);
        ser.serialize(1_700_000_000_123_456_789i64);
        ser.serialize(gid);
        assert_eq!(ser.finish().to_bytes().as_ref(), &a[..]);
        assert_eq!(parse_attachment(&a), Some((3, 1_700_000_000_123_456_789)));
        assert_eq!(parse_attachment(&a[..32]), None);
        // XXH3-128 of the empty input, whose value the reference implementation publishes.
        assert_eq!(
            xxhash_rust::xxh3::xxh3_128(b""),
            0x99aa06d3014798d86001c324468d497f
        );
    }
}

//! The `[driver]` table of `robot_pc.toml`: which driver the plant runs behind the enforcement
//! layer, and its typed settings — `kind = "simulated"` (the embedded default: the arm and
//! its virtual patient in the plant process) or `kind = "cia402"` with `[driver.cia402]` (two
//! CiA 402 servo drives over CANopen, on a SocketCAN interface or the drive simulator's
//! emulated bus).

use std::path::Path;

use serde::{Deserialize, Serialize};

use rehab_wire::check::{Check, ConfigError};

/// The `[driver]` table: its `kind`, and the settings of that kind in a sub-table
/// (`[driver.cia402]`). A plain struct, so that every serde format (the recording's postcard
/// attachment too) carries it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriverConfig {
    /// Which driver.
    pub kind: DriverKind,
    /// The CiA 402 drives' settings (`kind = "cia402"` only).
    #[serde(default)]
    pub cia402: Option<Cia402Config>,
}

/// The driver behind the plant's enforcement layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriverKind {
    /// The simulated arm in the plant process.
    #[default]
    Simulated,
    /// CiA 402 drives over CANopen (`[driver.cia402]`).
    Cia402,
}

impl DriverConfig {
    /// The CiA 402 settings, when that is the driver chosen.
    pub fn cia402(&self) -> Option<&Cia402Config> {
        match self.kind {
            DriverKind::Cia402 => self.cia402.as_ref(),
            DriverKind::Simulated => None,
        }
    }

    /// Checks the table against the session's period and hold time (the drives' watchdog must
    /// fire within the hold time).
    pub fn validate(
        &self,
        file: &Path,
        period_s: f64,
        hold_time_s: f64,
    ) -> Result<(), ConfigError> {
        let c = Check { file };
        match (self.kind, &self.cia402) {
            (DriverKind::Simulated, None) => Ok(()),
            (DriverKind::Simulated, Some(_)) => Err(c.err("driver.cia402", "is set but driver.kind is \"simulated\": choose kind = \"cia402\" or remove the table")),
            (DriverKind::Cia402, None) => Err(c.err("driver.cia402", "kind = \"cia402\" needs its [driver.cia402] table")),
            (DriverKind::Cia402, Some(d)) => d.validate(file, period_s, hold_time_s),
        }
    }
}

/// Where the CAN bus is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BusKind {
    /// A Linux SocketCAN interface (`interface`, e.g. `can0`): the real robot.
    Socketcan,
    /// The user-space bus of the drive simulator (`rehab-drive-sim`), over loopback: the
    /// bench-top robot without motors, and the tests.
    Emulated,
}

/// 0x6007: what each drive does on its own when the master goes silent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AbortConnection {
    /// Torque off at once (the power stage disabled).
    DisableVoltage,
    /// The drive's quick stop, then disabled.
    QuickStop,
}

/// `[driver.cia402]`: the CANopen bus, the master, the drives' watchdogs and each joint's drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cia402Config {
    /// SocketCAN (the real robot) or the drive simulator's emulated bus.
    pub bus: BusKind,
    /// The SocketCAN interface (and the name in the bus log).
    #[serde(default = "default_interface")]
    pub interface: String,
    /// The bus's bitrate; the emulated bus models its bit times.
    pub bitrate_bps: u32,
    /// The master's node id: its heartbeat's COB-ID, and what each drive's consumer watches.
    pub master_node_id: u8,
    /// The master's heartbeat period.
    pub heartbeat_producer_ms: u16,
    /// **The drive's watchdog**: each drive's heartbeat-consumer time (0x1016). At most the
    /// command hold time.
    pub drive_watchdog_ms: u16,
    /// Each drive's heartbeat period (0x1017) ...
    pub drive_heartbeat_ms: u16,
    /// ... and the silence after which the master declares the drive lost.
    pub drive_heartbeat_timeout_ms: u16,
    /// RPDO1's deadline on each drive (0x1400 sub 5); 0: none.
    pub rpdo_timeout_ms: u16,
    /// What each drive does when the master goes silent (0x6007).
    pub abort_connection: AbortConnection,
    /// Each drive must send its boot-up within this, ms.
    pub boot_timeout_ms: u32,
    /// An SDO transfer must be answered within this, ms.
    pub sdo_timeout_ms: u32,
    /// Each step of the CiA 402 state machine must be reached within this.
    pub state_timeout_ms: u32,
    /// After SYNC, the master waits this long for every drive's feedback.
    pub feedback_timeout_us: u32,
    /// Feedback frames lost in a row that stop the session (one alone is held and counted).
    pub max_lost_feedback: u32,
    /// One drive per joint, joint 1 first.
    pub joints: Vec<JointDriveConfig>,
    /// The drive simulator, where the bus is emulated.
    #[serde(default)]
    pub simulator: Option<DriveSimulatorConfig>,
}

fn default_interface() -> String {
    "can0".into()
}

/// One joint's drive: its node, the conversions between joint and drive units, its own limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointDriveConfig {
    /// The drive's CANopen node id (1–127).
    pub node_id: u8,
    /// Motor encoder counts per revolution.
    pub encoder_counts_per_rev: u32,
    /// Motor revolutions per joint revolution.
    pub gear_ratio: f64,
    /// +1 or −1.
    pub direction: i8,
    /// The motor's rated torque (0x6076): the drive's torque unit is ‰ of it.
    pub rated_torque_nm: f64,
    /// Encoder counts at joint angle 0.
    pub zero_offset_counts: i32,
    /// Software position limits written to the drive (0x607D), joint rad.
    pub position_min_rad: f64,
    /// Software position limit, upper (0x607D sub 2), joint rad.
    pub position_max_rad: f64,
    /// The drive's own torque ceiling (0x6072), joint N·m.
    pub max_torque_nm: f64,
    /// Where set: the whole device type 0x1000, and the identity 0x1018 sub 1 and 2.
    #[serde(default)]
    pub device_type: Option<u32>,
    /// The expected vendor id (0x1018 sub 1), where set.
    #[serde(default)]
    pub vendor_id: Option<u32>,
    /// The expected product code (0x1018 sub 2), where set.
    #[serde(default)]
    pub product_code: Option<u32>,
}

/// `[driver.cia402.simulator]`: the drive simulator's process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveSimulatorConfig {
    /// Its CPU: off the loop's core, as a drive's own processor is.
    #[serde(default)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (0: default scheduler).
    pub rt_priority: u8,
    /// Its SYNC watchdog: this many SYNC periods (0x1006) without one → EMCY 0x8100.
    pub sync_timeout_periods: u32,
}

impl Cia402Config {
    /// Checks the drives' settings: ids, timings against the period and the hold time, the
    /// conversions.
    pub fn validate(
        &self,
        file: &Path,
        period_s: f64,
        hold_time_s: f64,
    ) -> Result<(), ConfigError> {
        let c = Check { file };
        let f = |name: &str| format!("driver.cia402.{name}");
        if ![125_000, 250_000, 500_000, 1_000_000].contains(&self.bitrate_bps) {
            return Err(c.err(
                &f("bitrate_bps"),
                "must be a CiA 301 bitrate: 125000, 250000, 500000 or 1000000",
            ));
        }
        if !(1..=127).contains(&self.master_node_id) {
            return Err(c.err(&f("master_node_id"), "CANopen node ids are 1–127"));
        }
        let hold_ms = hold_time_s * 1e3;
        if self.drive_watchdog_ms == 0 || self.drive_watchdog_ms as f64 > hold_ms {
            return Err(c.err(&f("drive_watchdog_ms"), &format!("must be 1 ms to the command hold time ({hold_ms} ms): a plant that dies must mean no torque within the hold time")));
        }
        if self.heartbeat_producer_ms == 0
            || 2 * self.heartbeat_producer_ms > self.drive_watchdog_ms
        {
            return Err(c.err(&f("heartbeat_producer_ms"), "must be at least 1 ms and at most half of drive_watchdog_ms, or one late heartbeat trips the drives"));
        }
        if self.drive_heartbeat_ms == 0
            || self.drive_heartbeat_timeout_ms < 2 * self.drive_heartbeat_ms
        {
            return Err(c.err(
                &f("drive_heartbeat_timeout_ms"),
                "must be at least twice drive_heartbeat_ms (itself at least 1 ms)",
            ));
        }
        if self.rpdo_timeout_ms != 0 && (self.rpdo_timeout_ms as f64) < 2.0 * period_s * 1e3 {
            return Err(c.err(
                &f("rpdo_timeout_ms"),
                "must be 0 (none) or at least two control periods",
            ));
        }
        for (name, v, max) in [
            ("boot_timeout_ms", self.boot_timeout_ms, 60_000),
            ("sdo_timeout_ms", self.sdo_timeout_ms, 5_000),
            ("state_timeout_ms", self.state_timeout_ms, 10_000),
        ] {
            if v == 0 || v > max {
                return Err(c.err(&f(name), &format!("must be 1 to {max} ms")));
            }
        }
        if self.feedback_timeout_us == 0 || self.feedback_timeout_us as f64 >= period_s * 1e6 {
            return Err(c.err(
                &f("feedback_timeout_us"),
                &format!(
                    "must be above 0 and below the control period ({} µs)",
                    period_s * 1e6
                ),
            ));
        }
        if self.max_lost_feedback == 0 || self.max_lost_feedback as f64 * period_s > hold_time_s {
            return Err(c.err(
                &f("max_lost_feedback"),
                "must be at least 1 and span at most the command hold time",
            ));
        }
        if self.joints.len() != 2 {
            return Err(c.err(
                &f("joints"),
                &format!(
                    "the arm has two joints: two [[driver.joints]], got {}",
                    self.joints.len()
                ),
            ));
        }
        for (i, j) in self.joints.iter().enumerate() {
            j.validate(&c, &format!("driver.joints[{i}]"))?;
            if j.node_id == self.master_node_id
                || self.joints[..i].iter().any(|o| o.node_id == j.node_id)
            {
                return Err(c.err(
                    &format!("driver.joints[{i}].node_id"),
                    "must differ from the master's and the other joint's",
                ));
            }
        }
        if let (BusKind::Socketcan, Some(_)) = (self.bus, &self.simulator) {
            return Err(c.err(
                &f("simulator"),
                "a drive simulator needs bus = \"emulated\"",
            ));
        }
        if let Some(s) = &self.simulator {
            if s.rt_priority > 99 || s.sync_timeout_periods == 0 {
                return Err(c.err(
                    &f("simulator"),
                    "rt_priority is 0–99 and sync_timeout_periods at least 1",
                ));
            }
        }
        Ok(())
    }
}

impl JointDriveConfig {
    fn validate(&self, c: &Check, at: &str) -> Result<(), ConfigError> {
        let f = |name: &str| format!("{at}.{name}");
        if !(1..=127).contains(&self.node_id) {
            return Err(c.err(&f("node_id"), "CANopen node ids are 1–127"));
        }
        if self.encoder_counts_per_rev == 0 {
            return Err(c.err(&f("encoder_counts_per_rev"), "must be at least 1"));
        }
        c.positive(&f("gear_ratio"), self.gear_ratio)?;
        c.positive(&f("rated_torque_nm"), self.rated_torque_nm)?;
        c.positive(&f("max_torque_nm"), self.max_torque_nm)?;
        if self.direction != 1 && self.direction != -1 {
            return Err(c.err(&f("direction"), "must be 1 or -1"));
        }
        if !(self.position_min_rad.is_finite()
            && self.position_max_rad.is_finite()
            && self.position_min_rad < self.position_max_rad)
        {
            return Err(c.err(
                &f("position_max_rad"),
                "the position limits must be finite, min below max",
            ));
        }
        let permille = 1000.0 * self.max_torque_nm / (self.gear_ratio * self.rated_torque_nm);
        if permille > i16::MAX as f64 {
            return Err(c.err(
                &f("max_torque_nm"),
                "is beyond what the drive's 0x6072 (‰ of rated torque, 16 bits) can say",
            ));
        }
        let counts_per_rad =
            self.gear_ratio * self.encoder_counts_per_rev as f64 / std::f64::consts::TAU;
        let far = self.position_min_rad.abs().max(self.position_max_rad.abs()) * counts_per_rad
            + self.zero_offset_counts.unsigned_abs() as f64;
        if far > i32::MAX as f64 {
            return Err(c.err(
                &f("position_max_rad"),
                "the position limits do not fit the drive's 32-bit counts",
            ));
        }
        Ok(())
    }
}

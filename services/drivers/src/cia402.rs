//! Two CiA 402 servo drives in cyclic synchronous torque, one per joint, through the CANopen
//! master of [`rehab_canopen`]: the driver converts (joint rad and N·m ↔ counts and ‰ of
//! rated torque, [`rehab_cia402::units`]) and maps the master's errors to typed driver errors
//! naming joint and node. The lifecycle is the master's: configure (boot-up, identity, PDOs,
//! the drive watchdog armed), activate (operation enabled, checked), one exchange per period,
//! deactivate (disabled, checked).

use std::net::SocketAddr;
use std::time::Duration;

use rehab_canopen::master::{AbortConnection, CycleFault, Feedback};
use rehab_canopen::{
    CanBus, CycleError, DriveSettings, EmulatedBus, Master, MasterSettings, SocketCanBus,
};
use rehab_cia402::units::JointScaling;
use rehab_common::config::{self, BusKind, Cia402Config, JointDriveConfig};
use rehab_common::plant::{Driver, DriverCounts, DriverError, Reading, SetupError};
use rehab_common::robot::Vec2;

/// Two CiA 402 servo drives over CANopen, one per joint: configured and checked against the
/// `[driver]` table, their own watchdogs armed at activation, a torque per cycle (RPDO) and
/// the position feedback (TPDO) each period, stops and faults reported as [`DriverError`].
pub struct Cia402Driver {
    last_cycle: std::time::Instant,
    /// A waiting tick sends a halted cycle after this long without one (the master's
    /// heartbeat period: well inside every drive watchdog).
    keep_alive_after: Duration,
    /// The first cycle error, logged once (the plant stops on it; later periods repeat it).
    failed: Option<CycleError>,
    master: Master<Box<dyn CanBus>>,
    scalings: [JointScaling; 2],
    nodes: [u8; 2],
    reading: Reading,
}

/// A joint's drive units, from its config.
pub fn scaling(j: &JointDriveConfig) -> JointScaling {
    JointScaling {
        counts_per_rev: j.encoder_counts_per_rev,
        gear_ratio: j.gear_ratio,
        direction: j.direction,
        rated_torque_nm: j.rated_torque_nm,
        zero_offset_counts: j.zero_offset_counts,
    }
}

/// What the master configures on a joint's drive.
pub fn drive_settings(j: &JointDriveConfig) -> DriveSettings {
    let s = scaling(j);
    let (a, b) = (
        s.counts_saturating(j.position_min_rad),
        s.counts_saturating(j.position_max_rad),
    );
    DriveSettings {
        node: j.node_id,
        scaling: s,
        max_torque_permille: s.permille(j.max_torque_nm).unsigned_abs(),
        // A reversed joint swaps which end is the lower count.
        position_limits_counts: (a.min(b), a.max(b)),
        device_type: j.device_type,
        vendor_id: j.vendor_id,
        product_code: j.product_code,
    }
}

/// The master's settings from the config.
pub fn master_settings(c: &Cia402Config, period_s: f64) -> MasterSettings {
    let ms = |v: u32| Duration::from_millis(v as u64);
    MasterSettings {
        master_node: c.master_node_id,
        period: Duration::from_secs_f64(period_s),
        heartbeat_producer: ms(c.heartbeat_producer_ms as u32),
        drive_watchdog: ms(c.drive_watchdog_ms as u32),
        drive_heartbeat: ms(c.drive_heartbeat_ms as u32),
        drive_heartbeat_timeout: ms(c.drive_heartbeat_timeout_ms as u32),
        rpdo_timeout: ms(c.rpdo_timeout_ms as u32),
        abort_connection: match c.abort_connection {
            config::AbortConnection::DisableVoltage => AbortConnection::DisableVoltage,
            config::AbortConnection::QuickStop => AbortConnection::QuickStop,
        },
        boot_timeout: ms(c.boot_timeout_ms),
        sdo_timeout: ms(c.sdo_timeout_ms),
        state_timeout: ms(c.state_timeout_ms),
        feedback_timeout: Duration::from_micros(c.feedback_timeout_us as u64),
        max_lost_feedback: c.max_lost_feedback,
    }
}

impl Cia402Driver {
    /// Opens the bus (`emulated`: the drive simulator's address) and sets up the master; no
    /// frame is sent before [`Driver::configure`]. `feedback_wait` replaces the feedback
    /// timeout (lockstep's longer wait, so that drives stalled for less than it lose no frame,
    /// nor bit-identity with it).
    pub fn open(
        c: &Cia402Config,
        period_s: f64,
        emulated: Option<SocketAddr>,
        feedback_wait: Option<Duration>,
    ) -> Result<Cia402Driver, SetupError> {
        let setup = |e: rehab_canopen::BusError| SetupError(e.to_string());
        let bus: Box<dyn CanBus> = match (c.bus, emulated) {
            (BusKind::Socketcan, _) => Box::new(SocketCanBus::open(&c.interface).map_err(setup)?),
            (BusKind::Emulated, Some(addr)) => Box::new(EmulatedBus::connect(addr).map_err(setup)?),
            (BusKind::Emulated, None) => {
                return Err(SetupError(
                    "driver.bus = \"emulated\" needs the drive simulator's bus address (--can-bus)"
                        .into(),
                ))
            }
        };
        let drives: Vec<DriveSettings> = c.joints.iter().map(drive_settings).collect();
        let scalings = [scaling(&c.joints[0]), scaling(&c.joints[1])];
        let nodes = [c.joints[0].node_id, c.joints[1].node_id];
        let mut settings = master_settings(c, period_s);
        if let Some(w) = feedback_wait {
            settings.feedback_timeout = w;
        }
        Ok(Cia402Driver {
            last_cycle: std::time::Instant::now(),
            keep_alive_after: Duration::from_millis(c.heartbeat_producer_ms as u64),
            failed: None,
            master: Master::new(bus, settings, drives),
            scalings,
            nodes,
            reading: Reading {
                theta: Vec2::zeros(),
                theta_dot: Vec2::zeros(),
                tau_h_true: None,
                trig: None,
            },
        })
    }

    fn update_reading(&mut self) {
        for j in 0..2 {
            let Feedback {
                position_counts,
                velocity_counts_per_s,
                ..
            } = self.master.feedback(j);
            self.reading.theta[j] = self.scalings[j].rad(position_counts);
            self.reading.theta_dot[j] = self.scalings[j].rad_per_s(velocity_counts_per_s);
        }
    }

    fn driver_error(&self, e: CycleError) -> DriverError {
        let node = e.node;
        let joint = self.nodes.iter().position(|n| *n == node).unwrap_or(0) as u8;
        match e.fault {
            CycleFault::DriveFault { code } => DriverError::DriveFault { joint, node, code },
            CycleFault::HeartbeatLost => DriverError::DriveLost { joint, node },
            CycleFault::FeedbackLost { .. } => DriverError::FeedbackLost { joint, node },
            CycleFault::LeftOperation { statusword } => DriverError::DriveDisabled {
                joint,
                node,
                statusword,
            },
            CycleFault::Bus => DriverError::Bus,
        }
    }

    fn exchange(&mut self, torque: [i16; 2], halt: bool) -> Result<(), DriverError> {
        self.last_cycle = std::time::Instant::now();
        let r = self.master.exchange(&torque, halt);
        self.update_reading();
        r.map_err(|e| {
            if self.failed.is_none() {
                tracing::error!("CiA 402: {e}");
                self.failed = Some(e);
            }
            self.driver_error(e)
        })
    }
}

impl Driver for Cia402Driver {
    fn configure(&mut self) -> Result<(), SetupError> {
        self.master
            .configure()
            .map_err(|e| SetupError(e.to_string()))?;
        self.update_reading();
        Ok(())
    }

    fn activate(&mut self) -> Result<(), SetupError> {
        self.master
            .activate()
            .map_err(|e| SetupError(e.to_string()))
    }

    fn read(&mut self) -> Result<Reading, DriverError> {
        Ok(self.reading)
    }

    fn apply(&mut self, tau: &Vec2) -> Result<(), DriverError> {
        let t = [
            self.scalings[0].permille(tau[0]),
            self.scalings[1].permille(tau[1]),
        ];
        self.exchange(t, false)
    }

    fn estop_open(&self) -> Option<bool> {
        // The e-stop circuit is wired to the drives' safe torque off, not read by the master.
        None
    }

    fn hold(&mut self) -> Result<(), DriverError> {
        self.exchange([0, 0], true)
    }

    fn keep_alive(&mut self) -> Result<(), DriverError> {
        let bus = |_| DriverError::Bus;
        self.master.heartbeat_if_due().map_err(bus)?;
        if self.last_cycle.elapsed() >= self.keep_alive_after {
            // A halted cycle: SYNC and RPDO watchdogs fed, the drives hold, nothing advances.
            self.exchange([0, 0], true)?;
        }
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), SetupError> {
        self.master
            .deactivate()
            .map_err(|e| SetupError(e.to_string()))
    }

    fn counts(&self) -> DriverCounts {
        let c = self.master.counts();
        let clamp = |v: u64| v.min(u32::MAX as u64) as u32;
        DriverCounts {
            lost_feedback: clamp(c.lost_feedback),
            bad_frames: clamp(c.malformed + c.unknown + c.late_feedback),
        }
    }
}

//! The wire of the emulated bus (ISO 11898-1 at the frame level): every station queues its
//! frames in order (one transmit buffer, as a SocketCAN interface with the default queueing
//! discipline sends); when the bus goes idle the stations' first frames arbitrate and the
//! lowest identifier wins; a frame holds the bus for its bits at the bitrate
//! ([`CanFrame::bits_on_wire`]). Faults are injected by identifier at delivery: drop, delay or
//! corrupt. Time is handed in (ns): the medium has no clock.
//!
//! Frames are scheduled as soon as they are queued (their slot on the wire is committed then):
//! a frame queued later cannot win arbitration against one already scheduled, a simplification
//! of a real bus that never reorders frames of one cycle, since each station's queue is FIFO.

use std::collections::VecDeque;

use crate::frame::CanFrame;

/// What a fault rule does to the frames it matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultAction {
    /// Lost: it held the wire, nobody receives it.
    Drop,
    /// Delivered this much later than it left the wire.
    Delay {
        /// The delay, ns.
        ns: u64,
    },
    /// Corrupted on the wire: every receiver's CRC check fails (the emulated bus delivers
    /// the bytes with a data byte inverted and the CRC of the original, so that a receiver
    /// must check, as a CAN controller does).
    Corrupt,
}

/// A fault on frames of one identifier: after `skip` matching frames, the next `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultRule {
    /// The identifier (COB-ID) of the frames it matches.
    pub id: u16,
    /// What it does to them.
    pub action: FaultAction,
    /// Matching frames let through before it acts.
    pub skip: u64,
    /// Matching frames it acts on, after those.
    pub count: u64,
}

impl FaultRule {
    /// Parses `ID:ACTION[:SKIP[:COUNT]]`, ACTION one of `drop`, `corrupt`, `delay=NS`; the id in
    /// hex (`0x181` or `181`). Count defaults to 1, skip to 0.
    pub fn parse(text: &str) -> Result<FaultRule, String> {
        let mut parts = text.split(':');
        let id = parts.next().unwrap_or_default();
        let id = u16::from_str_radix(id.trim_start_matches("0x"), 16)
            .ok()
            .filter(|id| *id <= crate::frame::MAX_STANDARD_ID)
            .ok_or_else(|| format!("bus fault {text:?}: the id must be 11-bit hex"))?;
        let action = match parts.next() {
            Some("drop") => FaultAction::Drop,
            Some("corrupt") => FaultAction::Corrupt,
            Some(a) if a.starts_with("delay=") => FaultAction::Delay {
                ns: a[6..]
                    .parse()
                    .map_err(|_| format!("bus fault {text:?}: delay=NS needs nanoseconds"))?,
            },
            _ => {
                return Err(format!(
                    "bus fault {text:?}: the action is drop, corrupt or delay=NS"
                ))
            }
        };
        let number = |p: Option<&str>, default: u64| match p {
            None => Ok(default),
            Some(n) => n
                .parse()
                .map_err(|_| format!("bus fault {text:?}: {n:?} is not a count")),
        };
        let skip = number(parts.next(), 0)?;
        let count = number(parts.next(), 1)?;
        if parts.next().is_some() {
            return Err(format!("bus fault {text:?}: ID:ACTION[:SKIP[:COUNT]]"));
        }
        Ok(FaultRule {
            id,
            action,
            skip,
            count,
        })
    }
}

/// A frame leaving the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Delivery {
    /// The frame.
    pub frame: CanFrame,
    /// The station that sent it.
    pub from: usize,
    /// When its last bit left the wire (plus any injected delay), ns.
    pub at_ns: u64,
    /// When its transmission started, ns.
    pub started_ns: u64,
    /// `false`: dropped by a fault (it held the wire; nobody receives it).
    pub delivered: bool,
    /// Corrupted on the wire: its datagram carries the wrong CRC.
    pub corrupted: bool,
}

impl Delivery {
    /// The bytes a receiver gets: the frame's datagram, or, corrupted, with one data byte
    /// inverted under the original CRC.
    pub fn datagram(&self) -> [u8; 16] {
        let mut d = self.frame.to_datagram();
        if self.corrupted {
            d[8] ^= 0xFF;
            if self.frame.data().is_empty() {
                d[3] ^= 0x01;
            }
        }
        d
    }
}

/// What the wire carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Frames the wire carried.
    pub frames: u64,
    /// Bits on the wire ([`CanFrame::bits_on_wire`]: worst-case stuffing, the interframe space).
    pub bits: u64,
    /// Frames dropped by a fault rule.
    pub dropped: u64,
    /// Frames corrupted by a fault rule.
    pub corrupted: u64,
    /// Frames delayed by a fault rule.
    pub delayed: u64,
    /// The longest a frame waited in its station's queue for the wire, ns.
    pub worst_queueing_ns: u64,
}

/// The emulated wire: each station's frames queued in order, arbitrating by identifier
/// when the bus goes idle, each holding the wire for its bits at the bitrate, the fault rules
/// applied at delivery. Time is handed in (ns): it has no clock.
#[derive(Debug, Clone)]
pub struct Medium {
    bitrate_bps: u32,
    free_at_ns: u64,
    queues: Vec<VecDeque<(CanFrame, u64)>>,
    rules: Vec<(FaultRule, u64)>,
    stats: BusStats,
}

impl Medium {
    /// A wire at this bitrate for `stations` stations, with these fault rules.
    pub fn new(bitrate_bps: u32, stations: usize, rules: Vec<FaultRule>) -> Medium {
        Medium {
            bitrate_bps,
            free_at_ns: 0,
            queues: vec![VecDeque::new(); stations],
            rules: rules.into_iter().map(|r| (r, 0)).collect(),
            stats: BusStats::default(),
        }
    }

    /// What the wire carried so far.
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    /// When the wire is next idle, ns.
    pub fn free_at_ns(&self) -> u64 {
        self.free_at_ns
    }

    /// Queues a frame of `station` at `now_ns`.
    pub fn enqueue(&mut self, station: usize, frame: CanFrame, now_ns: u64) {
        if let Some(q) = self.queues.get_mut(station) {
            q.push_back((frame, now_ns));
        }
    }

    /// The next frame off the wire, arbitrated among the stations' first frames; `None` when
    /// every queue is empty.
    pub fn transmit_next(&mut self) -> Option<Delivery> {
        let earliest = self
            .queues
            .iter()
            .filter_map(|q| q.front())
            .map(|f| f.1)
            .min()?;
        let start = self.free_at_ns.max(earliest);
        let (station, _) = self
            .queues
            .iter()
            .enumerate()
            .filter_map(|(i, q)| q.front().map(|f| (i, f)))
            .filter(|(_, f)| f.1 <= start)
            .min_by_key(|(i, f)| (f.0.id(), *i))?;
        let (frame, queued) = self.queues[station].pop_front()?;
        let end = start + frame.wire_time_ns(self.bitrate_bps);
        self.free_at_ns = end;
        let s = &mut self.stats;
        s.frames += 1;
        s.bits += frame.bits_on_wire() as u64;
        s.worst_queueing_ns = s.worst_queueing_ns.max(start - queued);
        let mut d = Delivery {
            frame,
            from: station,
            at_ns: end,
            started_ns: start,
            delivered: true,
            corrupted: false,
        };
        self.apply_faults(&mut d);
        Some(d)
    }

    fn apply_faults(&mut self, d: &mut Delivery) {
        let id = d.frame.id();
        for (rule, seen) in self.rules.iter_mut().filter(|(r, _)| r.id == id) {
            *seen += 1;
            if *seen <= rule.skip || *seen > rule.skip + rule.count {
                continue;
            }
            match rule.action {
                FaultAction::Drop => {
                    d.delivered = false;
                    self.stats.dropped += 1;
                }
                FaultAction::Delay { ns } => {
                    d.at_ns += ns;
                    self.stats.delayed += 1;
                }
                FaultAction::Corrupt => {
                    d.corrupted = true;
                    self.stats.corrupted += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(id: u16, n: usize) -> CanFrame {
        CanFrame::new(id, &[0u8; 8][..n]).unwrap()
    }

    #[test]
    fn the_lowest_id_wins_and_each_frame_holds_the_wire_for_its_bits() {
        let mut m = Medium::new(1_000_000, 3, vec![]);
        m.enqueue(1, f(0x182, 8), 0);
        m.enqueue(2, f(0x181, 8), 0);
        m.enqueue(0, f(0x080, 0), 0);
        let order: Vec<(u16, u64)> = std::iter::from_fn(|| m.transmit_next())
            .map(|d| (d.frame.id(), d.at_ns))
            .collect();
        assert_eq!(
            order,
            vec![(0x080, 55_000), (0x181, 190_000), (0x182, 325_000)]
        );
        assert_eq!(m.stats().bits, 55 + 135 + 135);
    }

    #[test]
    fn a_station_sends_in_its_own_order() {
        // The master's RPDOs go before its SYNC, though SYNC's id is lower.
        let mut m = Medium::new(1_000_000, 1, vec![]);
        for id in [0x201, 0x202, 0x080] {
            m.enqueue(0, f(id, 4.min(id as usize)), 10);
        }
        let ids: Vec<u16> = std::iter::from_fn(|| m.transmit_next())
            .map(|d| d.frame.id())
            .collect();
        assert_eq!(ids, vec![0x201, 0x202, 0x080]);
    }

    #[test]
    fn an_idle_bus_starts_a_frame_when_it_is_queued() {
        let mut m = Medium::new(500_000, 1, vec![]);
        m.enqueue(0, f(0x080, 0), 1_000_000);
        let d = m.transmit_next().unwrap();
        assert_eq!((d.started_ns, d.at_ns), (1_000_000, 1_110_000));
    }

    #[test]
    fn faults_hit_the_frames_they_name_and_are_counted() {
        let rules = vec![
            FaultRule::parse("0x181:drop:1:2").unwrap(),
            FaultRule::parse("182:corrupt").unwrap(),
            FaultRule::parse("283:delay=5000").unwrap(),
        ];
        let mut m = Medium::new(1_000_000, 1, rules);
        let mut dropped = vec![];
        for _ in 0..4 {
            m.enqueue(0, f(0x181, 8), 0);
            dropped.push(!m.transmit_next().unwrap().delivered);
        }
        assert_eq!(dropped, vec![false, true, true, false]);
        m.enqueue(0, f(0x182, 8), 0);
        let d = m.transmit_next().unwrap();
        assert!(d.corrupted);
        assert!(
            CanFrame::from_datagram(&d.datagram()).is_err(),
            "a corrupted frame fails its CRC"
        );
        m.enqueue(0, f(0x283, 4), 0);
        let d = m.transmit_next().unwrap();
        assert_eq!(d.at_ns - d.started_ns, 95_000 + 5000);
        let s = m.stats();
        assert_eq!((s.dropped, s.corrupted, s.delayed), (2, 1, 1));
        for bad in [
            "",
            "0x800:drop",
            "181:explode",
            "181:delay=x",
            "181:drop:1:2:3",
        ] {
            assert!(FaultRule::parse(bad).is_err(), "{bad:?}");
        }
    }
}

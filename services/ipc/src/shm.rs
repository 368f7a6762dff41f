//! The samples as they lie in iceoryx2's shared memory. The types themselves are the control
//! core's (`rehab_common::samples`: `#[repr(C)]`, arrays and integers only) and know no
//! transport; here each is wrapped in [`Shm`], `#[repr(transparent)]` (the same layout), and
//! marked zero-copy with a stable type name (`rehab::JointState`, …) so that the processes of a
//! group agree on it.

use iceoryx2::prelude::ZeroCopySend;
use rehab_common::samples::{Estimate, JointState, StageStatus, SupervisorCommand, TorqueCommand};
use rehab_common::teleop::sample::{TeleopSample, TeleopVerdict};

/// A sample of the control core in shared memory.
#[repr(transparent)]
#[derive(Debug, Clone, Copy)]
pub struct Shm<T>(pub T);

macro_rules! zero_copy {
    ($($t:ty => $name:literal),* $(,)?) => {$(
        // SAFETY: `$t` is `#[repr(C)]` with only fixed-size arrays, integers and floats: no
        // pointer, reference or handle; `Shm` is transparent over it. Every process of a group
        // is built from the same source, so the layout behind the name is the same.
        unsafe impl ZeroCopySend for Shm<$t> {
            unsafe fn type_name() -> &'static str {
                $name
            }
        }
    )*};
}

zero_copy! {
    JointState => "rehab::JointState",
    Estimate => "rehab::Estimate",
    TorqueCommand => "rehab::TorqueCommand",
    SupervisorCommand => "rehab::SupervisorCommand",
    StageStatus => "rehab::StageStatus",
    TeleopSample => "rehab::TeleopSample",
    TeleopVerdict => "rehab::TeleopVerdict",
}

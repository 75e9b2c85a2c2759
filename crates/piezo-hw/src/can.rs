//! CAN frames as the transports see them (independent of any driver).

/// Largest CAN FD payload.
pub const FD_MAX_LEN: usize = 64;

/// Payload lengths a CAN FD frame can have, indexed by DLC code 0..=15.
pub const FD_DLC_LEN: [u8; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// DLC code for a payload of `len` bytes (the smallest one that holds it),
/// `None` above 64 bytes.
pub fn len_to_dlc(len: usize) -> Option<u8> {
    FD_DLC_LEN.iter().position(|&l| usize::from(l) >= len).and_then(|p| u8::try_from(p).ok())
}

/// Payload length of DLC code `dlc` (`None` above 15).
pub fn dlc_to_len(dlc: u8) -> Option<usize> {
    FD_DLC_LEN.get(usize::from(dlc)).map(|&l| usize::from(l))
}

/// Round `len` up to the next valid CAN FD payload length.
pub fn fd_padded_len(len: usize) -> Option<usize> {
    len_to_dlc(len).and_then(dlc_to_len)
}

/// A CAN or CAN FD frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    /// Identifier: 11 bits, or 29 bits if `extended`.
    pub id: u32,
    /// 29-bit identifier.
    pub extended: bool,
    /// Remote transmission request (classic CAN only, no data).
    pub remote: bool,
    /// CAN FD frame.
    pub fd: bool,
    /// CAN FD bit-rate switch.
    pub brs: bool,
    /// Payload length: 0..=8 classic, a valid FD length for FD frames.
    /// For remote frames, the requested DLC.
    pub len: u8,
    /// Payload; bytes past `len` are zero.
    pub data: [u8; FD_MAX_LEN],
}

impl CanFrame {
    /// A classic data frame with an 11-bit id. `None` if the id or the
    /// length is out of range.
    pub fn classic(id: u16, data: &[u8]) -> Option<CanFrame> {
        if id > 0x7FF || data.len() > 8 {
            return None;
        }
        Some(Self::build(u32::from(id), false, false, data))
    }

    /// A CAN FD data frame with an 11-bit id and bit-rate switch; `data` is
    /// zero-padded to the next valid FD length.
    pub fn fd(id: u16, data: &[u8]) -> Option<CanFrame> {
        if id > 0x7FF {
            return None;
        }
        let len = fd_padded_len(data.len())?;
        let mut f = Self::build(u32::from(id), false, true, data);
        f.brs = true;
        f.len = u8::try_from(len).ok()?;
        Some(f)
    }

    fn build(id: u32, extended: bool, fd: bool, data: &[u8]) -> CanFrame {
        let mut buf = [0u8; FD_MAX_LEN];
        let n = data.len().min(FD_MAX_LEN);
        buf[..n].copy_from_slice(&data[..n]);
        CanFrame { id, extended, remote: false, fd, brs: false, len: n as u8, data: buf }
    }

    /// The payload bytes.
    pub fn payload(&self) -> &[u8] {
        let n = usize::from(self.len).min(FD_MAX_LEN);
        if self.remote {
            &[]
        } else {
            &self.data[..n]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dlc_tables() {
        assert_eq!(len_to_dlc(0), Some(0));
        assert_eq!(len_to_dlc(8), Some(8));
        assert_eq!(len_to_dlc(9), Some(9));
        assert_eq!(len_to_dlc(16), Some(10));
        assert_eq!(len_to_dlc(64), Some(15));
        assert_eq!(len_to_dlc(65), None);
        assert_eq!(fd_padded_len(9), Some(12));
        assert_eq!(dlc_to_len(16), None);
    }

    #[test]
    fn frames() {
        assert!(CanFrame::classic(0x800, &[]).is_none());
        assert!(CanFrame::classic(0x7FF, &[0; 9]).is_none());
        let f = CanFrame::fd(0x123, &[1; 9]).expect("fd frame");
        assert_eq!(f.len, 12);
        assert_eq!(f.payload(), &[1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0]);
    }
}

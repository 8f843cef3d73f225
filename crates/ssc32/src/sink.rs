//! Where command bytes go: a serial port, or anything else that takes bytes
//! (a buffer in tests, the simulator's bus in the `sim` backend).

use serialport::SerialPort;
use std::io::Write;
use std::time::Duration;

/// The SSC-32's default baud rate.
pub const BAUD: u32 = 9600;

/// A destination for command bytes. Each call carries whole commands.
pub trait ByteSink {
    /// Writes `bytes` completely.
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()>;
}

impl ByteSink for Vec<u8> {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.extend_from_slice(bytes);
        Ok(())
    }
}

impl<S: ByteSink + ?Sized> ByteSink for &mut S {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        (**self).send(bytes)
    }
}

impl<S: ByteSink + ?Sized> ByteSink for Box<S> {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        (**self).send(bytes)
    }
}

/// A sink that hands each command to a closure (e.g. to publish it).
pub struct FnSink<F>(pub F);

impl<F: FnMut(&[u8]) -> std::io::Result<()>> ByteSink for FnSink<F> {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        (self.0)(bytes)
    }
}

impl<F> std::fmt::Debug for FnSink<F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FnSink")
    }
}

/// The SSC-32 on a serial port: 8N1, no flow control.
pub struct SerialSink {
    port: Box<dyn SerialPort>,
}

impl std::fmt::Debug for SerialSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialSink")
            .field("port", &self.port.name())
            .finish()
    }
}

impl SerialSink {
    /// Opens `path` (e.g. `/dev/ttyUSB0`) at `baud` ([`BAUD`] for the board's
    /// default), 8 data bits, no parity, one stop bit, no flow control.
    pub fn open(path: &str, baud: u32) -> serialport::Result<SerialSink> {
        let port = serialport::new(path, baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(500))
            .open()?;
        Ok(SerialSink { port })
    }

    /// Wraps a port opened elsewhere.
    pub fn from_port(port: Box<dyn SerialPort>) -> SerialSink {
        SerialSink { port }
    }

    /// The port's settings, for checks and logs.
    pub fn port(&self) -> &dyn SerialPort {
        self.port.as_ref()
    }
}

impl ByteSink for SerialSink {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.port.write_all(bytes)?;
        self.port.flush()
    }
}

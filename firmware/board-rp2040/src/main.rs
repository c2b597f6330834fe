//! The LED panel on an RP2040: UART0 (GP0 TX, GP1 RX) to the host, or with the `usb`
//! feature the RP2040's own USB port as a vendor-class interface with one bulk endpoint
//! each way (the daemon's `lights.device.backend = "usb"`); 16 LED enables on GP2..GP17,
//! the constant-current driver's set point as PWM on GP18, the camera shutter output on
//! GP19 and the trigger input on GP20 (rising edge). Wiring only: every decision is
//! `reflectd_firmware::Panel`'s, every byte `wire::Link`'s, every pin `board::Board`'s.
#![no_std]
#![no_main]

use core::cell::RefCell;

use embassy_executor::Spawner;
use embassy_rp::gpio::{Input, Level, Output, Pull};
use embassy_rp::peripherals::UART0;
use embassy_rp::pwm::{Config as PwmConfig, Pwm};
use embassy_rp::uart::{BufferedInterruptHandler, BufferedUart, Config as UartConfig};
use embassy_rp::bind_interrupts;
use embassy_time::{Duration, Instant, Ticker};
use embedded_io_async::{Read, Write};
use panic_halt as _;
use reflectd_firmware::board::Board;
use reflectd_firmware::wire::{Link, MAX_FRAME};
use reflectd_firmware::{Panel, PanelLimits};
use static_cell::StaticCell;

bind_interrupts!(struct Irqs {
    UART0_IRQ => BufferedInterruptHandler<UART0>;
});

/// The current at full PWM duty of the driver's set point (board-specific).
const FULL_SCALE_MA: u16 = 1000;

/// One task at a time touches the panel (the executor is single-threaded).
static PANEL: StaticCell<RefCell<Panel>> = StaticCell::new();

fn now_ms() -> u64 {
    Instant::now().as_millis()
}

#[embassy_executor::main]
async fn main(spawner: Spawner) {
    let p = embassy_rp::init(Default::default());
    let panel = PANEL.init(RefCell::new(Panel::new(PanelLimits::default())));

    let enables = [
        Output::new(p.PIN_2, Level::Low),
        Output::new(p.PIN_3, Level::Low),
        Output::new(p.PIN_4, Level::Low),
        Output::new(p.PIN_5, Level::Low),
        Output::new(p.PIN_6, Level::Low),
        Output::new(p.PIN_7, Level::Low),
        Output::new(p.PIN_8, Level::Low),
        Output::new(p.PIN_9, Level::Low),
        Output::new(p.PIN_10, Level::Low),
        Output::new(p.PIN_11, Level::Low),
        Output::new(p.PIN_12, Level::Low),
        Output::new(p.PIN_13, Level::Low),
        Output::new(p.PIN_14, Level::Low),
        Output::new(p.PIN_15, Level::Low),
        Output::new(p.PIN_16, Level::Low),
        Output::new(p.PIN_17, Level::Low),
    ];
    let mut pwm_config = PwmConfig::default();
    pwm_config.top = 999;
    let (current, _) = Pwm::new_output_a(p.PWM_SLICE1, p.PIN_18, pwm_config).split();
    let shutter = Output::new(p.PIN_19, Level::Low);
    let Some(current) = current else { return };
    let Ok(board) = Board::new(enables, current, shutter, FULL_SCALE_MA) else {
        return;
    };
    let trigger = Input::new(p.PIN_20, Pull::Down);
    spawner.must_spawn(triggers(trigger, panel));

    #[cfg(feature = "usb")]
    {
        usb_link::serve(spawner, p.USB, panel, board).await;
    }

    #[cfg(not(feature = "usb"))]
    serve_uart(p.UART0, p.PIN_0, p.PIN_1, panel, board).await;
}

/// The wire protocol on UART0 at 115200 8N1.
#[cfg(not(feature = "usb"))]
async fn serve_uart(
    uart0: embassy_rp::peripherals::UART0,
    tx_pin: embassy_rp::peripherals::PIN_0,
    rx_pin: embassy_rp::peripherals::PIN_1,
    panel: &'static RefCell<Panel>,
    mut board: Pins,
) {
    static TX: StaticCell<[u8; 2 * MAX_FRAME]> = StaticCell::new();
    static RX: StaticCell<[u8; 2 * MAX_FRAME]> = StaticCell::new();
    let mut config = UartConfig::default();
    config.baudrate = 115_200;
    let uart = BufferedUart::new(
        uart0,
        tx_pin,
        rx_pin,
        Irqs,
        TX.init([0; 2 * MAX_FRAME]),
        RX.init([0; 2 * MAX_FRAME]),
        config,
    );
    let (mut tx, mut rx) = uart.split();

    let mut link = Link::default();
    let mut out = [0u8; MAX_FRAME];
    let mut ticker = Ticker::every(Duration::from_millis(1));
    let mut byte = [0u8; 1];
    loop {
        // Bytes from the host, or the 1 ms timer: either way the pins follow the panel.
        match embassy_futures::select::select(rx.read(&mut byte), ticker.next()).await {
            embassy_futures::select::Either::First(Ok(1)) => {
                let reply = link.receive(&mut panel.borrow_mut(), byte[0], now_ms(), &mut out);
                if let Some(n) = reply {
                    let _ = tx.write_all(&out[..n]).await;
                }
            }
            _ => panel.borrow_mut().tick(now_ms()),
        }
        if board.apply(&panel.borrow(), now_ms()).is_err() {
            let _ = board.all_off();
        }
    }
}

/// The board's pins as `Board` drives them.
type Pins = Board<Output<'static>, embassy_rp::pwm::PwmOutput<'static>, Output<'static>, 16>;

/// The wire protocol on the RP2040's USB port: a vendor-class interface (class 0xFF) with
/// a bulk OUT and a bulk IN endpoint of 64 bytes, carrying the same COBS frames as the
/// UART. Each answer goes out in 64-byte packets, ended by a short (or zero-length)
/// packet, so the host's one-packet reads never split a transfer.
#[cfg(feature = "usb")]
mod usb_link {
    use super::*;
    use embassy_rp::peripherals::USB;
    use embassy_rp::usb::{Driver, InterruptHandler};
    use embassy_usb::driver::{Endpoint, EndpointIn, EndpointOut};
    use embassy_usb::{Builder, Config, UsbDevice};

    bind_interrupts!(struct UsbIrqs {
        USBCTRL_IRQ => InterruptHandler<USB>;
    });

    /// pid.codes' test range: replace with the lab's own vendor and product ids.
    pub const VENDOR_ID: u16 = 0x1209;
    pub const PRODUCT_ID: u16 = 0x0001;
    const PACKET: usize = 64;

    #[embassy_executor::task]
    async fn run_usb(mut device: UsbDevice<'static, Driver<'static, USB>>) -> ! {
        device.run().await
    }

    pub async fn serve(
        spawner: Spawner,
        usb: USB,
        panel: &'static RefCell<Panel>,
        mut board: Pins,
    ) {
        let driver = Driver::new(usb, UsbIrqs);
        let mut config = Config::new(VENDOR_ID, PRODUCT_ID);
        config.manufacturer = Some("reflectd");
        config.product = Some("LED panel");
        config.serial_number = Some("0001");
        config.max_packet_size_0 = 64;

        static CONFIG_DESC: StaticCell<[u8; 256]> = StaticCell::new();
        static BOS_DESC: StaticCell<[u8; 256]> = StaticCell::new();
        static MSOS_DESC: StaticCell<[u8; 256]> = StaticCell::new();
        static CONTROL_BUF: StaticCell<[u8; 64]> = StaticCell::new();
        let mut builder = Builder::new(
            driver,
            config,
            CONFIG_DESC.init([0; 256]),
            BOS_DESC.init([0; 256]),
            MSOS_DESC.init([0; 256]),
            CONTROL_BUF.init([0; 64]),
        );
        let mut function = builder.function(0xff, 0, 0);
        let mut interface = function.interface();
        let mut alt = interface.alt_setting(0xff, 0, 0, None);
        let mut from_host = alt.endpoint_bulk_out(PACKET as u16);
        let mut to_host = alt.endpoint_bulk_in(PACKET as u16);
        drop(function);
        spawner.must_spawn(run_usb(builder.build()));

        let mut link = Link::default();
        let mut out = [0u8; MAX_FRAME];
        let mut packet = [0u8; PACKET];
        let mut ticker = Ticker::every(Duration::from_millis(1));
        loop {
            from_host.wait_enabled().await;
            match embassy_futures::select::select(from_host.read(&mut packet), ticker.next())
                .await
            {
                embassy_futures::select::Either::First(Ok(n)) => {
                    for &b in &packet[..n] {
                        let reply = link.receive(&mut panel.borrow_mut(), b, now_ms(), &mut out);
                        if let Some(len) = reply {
                            for chunk in out[..len].chunks(PACKET) {
                                let _ = to_host.write(chunk).await;
                            }
                            if len % PACKET == 0 {
                                let _ = to_host.write(&[]).await;
                            }
                        }
                    }
                }
                // Unplugged (the watchdog turns the LEDs off), or the 1 ms timer.
                _ => panel.borrow_mut().tick(now_ms()),
            }
            if board.apply(&panel.borrow(), now_ms()).is_err() {
                let _ = board.all_off();
            }
        }
    }
}

/// Each rising edge on the trigger input advances a running sequence.
#[embassy_executor::task]
async fn triggers(mut input: Input<'static>, panel: &'static RefCell<Panel>) {
    loop {
        input.wait_for_rising_edge().await;
        panel.borrow_mut().trigger_input(now_ms());
    }
}
